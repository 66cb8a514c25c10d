"""A caching wrapper around the C compiler for CasADi's shell JIT.

CasADi calls `<compiler> <flags> -c SRC -o OBJ`; this script stands in for the
compiler: it keys the object file on the source text, the flags and the
compiler's version, copies a cached object if there is one, and otherwise
compiles and stores it (atomically, so parallel workers can share the cache).

Cache folder: $DELTA_JIT_CACHE, else ~/.cache/delta-workbench/jit.
Usage (by CasADi): python jit_cache.py gcc -O1 -fPIC -c SRC -o OBJ
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def cache_dir() -> Path:
    root = os.environ.get("DELTA_JIT_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "delta-workbench" / "jit"


def _version(cc: str) -> bytes:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, check=False).stdout
    except OSError:
        return b""


def _call(cmd: list[str]) -> int:
    try:
        return subprocess.call(cmd)
    except OSError:
        return 127  # no compiler: CasADi fails the JIT and the caller falls back


def main(argv: list[str]) -> int:
    if not argv:
        return 2
    cc, args = argv[0], argv[1:]
    if "-c" not in args or "-o" not in args:
        return _call([cc, *args])
    src = Path(args[args.index("-c") + 1])
    out = Path(args[args.index("-o") + 1])
    flags = [a for i, a in enumerate(args) if a not in ("-c", "-o") and args[i - 1] not in ("-c", "-o")]
    h = hashlib.sha256()
    h.update(src.read_bytes())
    h.update("\0".join(flags).encode())
    h.update(_version(cc))
    key = h.hexdigest()
    try:
        folder = cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
        hit = folder / f"{key}.o"
        if hit.exists():
            shutil.copyfile(hit, out)
            return 0
    except OSError:
        folder = None  # an unusable cache: just compile
    rc = _call([cc, *args])
    if rc == 0 and folder is not None:
        try:
            fd, tmp = tempfile.mkstemp(dir=folder, suffix=".o.tmp")
            os.close(fd)
            shutil.copyfile(out, tmp)
            os.replace(tmp, folder / f"{key}.o")
        except OSError:
            pass
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
