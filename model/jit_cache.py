"""A caching wrapper around the C compiler and linker for CasADi's shell JIT.

CasADi calls `<compiler> <flags> -c SRC -o OBJ`, then `<linker> OBJ -o LIB -shared`;
this script stands in for both: it keys the output on its inputs' bytes, the flags
and the compiler (its resolved path, size and time stamp), copies a cached output if
there is one, and otherwise runs the compiler and stores what it wrote (atomically, so
parallel workers can share the cache).

It is kept fast (`python -I -S`, standard library only, nothing run on a hit): CasADi
runs it through system(), which ignores SIGINT in the calling process until it
returns. A Ctrl-C from a terminal or a notebook kernel reaches the whole process
group, this script included: it then leaves INTERRUPTED in its working folder (the
integrator's JIT folder) before it exits, so that the build says KeyboardInterrupt
rather than a failed compilation (model/dae.py). A SIGINT sent to the calling process
alone in that window is lost (docs/python.md, "Stopping").

Cache folder: $DELTA_JIT_CACHE, else ~/.cache/delta-workbench/jit.
Usage (by CasADi): python -I -S jit_cache.py gcc -O1 -fPIC -c SRC -o OBJ
"""

from __future__ import annotations

import os
import signal

INTERRUPTED = "jit-interrupted"  # left in the working folder when a SIGINT ends this script


def _interrupted(signum, frame) -> None:
    try:
        os.close(os.open(INTERRUPTED, os.O_CREAT | os.O_WRONLY, 0o644))
    finally:
        os._exit(130)


if __name__ == "__main__":  # first, before the imports below: a Ctrl-C from here on leaves the mark
    signal.signal(signal.SIGINT, _interrupted)

import hashlib  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402


def cache_dir() -> Path:
    root = os.environ.get("DELTA_JIT_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "delta-workbench" / "jit"


def _which(cc: str) -> str | None:
    if os.sep in cc:
        return cc if os.path.exists(cc) else None
    for folder in os.environ.get("PATH", os.defpath).split(os.pathsep):
        path = os.path.join(folder or ".", cc)
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path
    return None


def _version(cc: str) -> bytes:
    """What tells one compiler from another without running it: its resolved path, size and time stamp."""
    path = _which(cc)
    if path is None:
        return b""
    real = os.path.realpath(path)
    st = os.stat(real)
    return f"{real}\0{st.st_size}\0{st.st_mtime_ns}".encode()


def _call(cmd: list[str]) -> int:
    import subprocess

    try:
        rc = subprocess.call(cmd)
    except OSError:
        return 127  # no compiler: CasADi fails the JIT and the caller falls back
    if rc == -signal.SIGINT:  # the compiler got the group's Ctrl-C first
        _interrupted(signal.SIGINT, None)
    return rc


def _copy(src: Path, dst: Path) -> None:
    dst.write_bytes(src.read_bytes())


def main(argv: list[str]) -> int:
    if not argv:
        return 2
    cc, args = argv[0], argv[1:]
    if "-o" not in args:
        return _call([cc, *args])
    out = Path(args[args.index("-o") + 1])
    if "-c" in args:  # compile: the source's text
        inputs = [Path(args[args.index("-c") + 1])]
        suffix = ".o"
    else:  # link: the objects' bytes
        inputs = [Path(a) for i, a in enumerate(args) if a.endswith(".o") and args[i - 1] != "-o"]
        suffix = ".so"
        if not inputs:
            return _call([cc, *args])
    flags = [a for i, a in enumerate(args) if a not in ("-c", "-o") and args[i - 1] not in ("-c", "-o")
             and Path(a) not in inputs]
    h = hashlib.sha256()
    for src in inputs:
        h.update(src.read_bytes())
        h.update(b"\0")
    h.update("\0".join(flags).encode())
    h.update(_version(cc))
    key = h.hexdigest()
    try:
        folder = cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
        hit = folder / f"{key}{suffix}"
        if hit.exists():
            _copy(hit, out)
            return 0
    except OSError:
        folder = None  # an unusable cache: just compile
    rc = _call([cc, *args])
    if rc == 0 and folder is not None:
        tmp = folder / f"{key}{suffix}.{os.getpid()}.tmp"
        try:
            _copy(out, tmp)
            os.replace(tmp, folder / f"{key}{suffix}")
        except OSError:
            try:
                tmp.unlink()
            except OSError:
                pass
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
