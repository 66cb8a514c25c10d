"""Recover a journal file that no Optuna client can read any more.

    python -m tuning.recover runs/optuna-journal.log

Keeps every record that parses (and that Optuna's replay accepts), moves the rest
to `<log>.torn` (one piece per line) and writes the result atomically (a temporary
file in the same folder, fsynced, renamed over the journal), after a copy of the
original to `<log>.bak` (`.bak.2`, ... when that exists). A line that is a torn
record with a whole record glued onto it (what an append after a crash produced)
keeps the whole record and drops the fragment. The journal's lock is held
throughout, so no writer appends meanwhile; stop the processes that use the study
first (readers keep offsets into the old file). Then it loads the recovered file
with stock Optuna and prints how many studies and trials survive.

Exit codes: 0 recovered (or nothing to recover), 1 the result does not load, 2 bad input.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.storages.journal._storage import JournalStorageReplayResult
from optuna.trial import TrialState

from .cli import ArgumentParser, run_cli
from .paths import can_append, can_create_in, can_read
from .storage import StorageError, journal_lock, keep_torn

RECORD_START = b'{"op_code":'


@dataclass
class Split:
    kept: list[bytes] = field(default_factory=list)  # whole lines, newline included
    dropped: list[bytes] = field(default_factory=list)  # the bytes moved to <log>.torn
    salvaged: int = 0  # records cut out of a line that began with a torn fragment

    @property
    def dropped_bytes(self) -> int:
        return sum(len(p) for p in self.dropped)


def _accepts(replay: JournalStorageReplayResult, line: bytes) -> bool:
    """The line is one JSON record that Optuna's replay applies without an error."""
    try:
        rec = json.loads(line)
    except (ValueError, UnicodeDecodeError):
        return False
    if not isinstance(rec, dict) or not isinstance(rec.get("op_code"), int):
        return False
    try:
        replay.apply_logs([rec])
    except Exception:
        return False
    return True


def split_records(data: bytes) -> Split:
    """Sort a journal's bytes into the records that survive and the pieces that do not."""
    out = Split()
    replay = JournalStorageReplayResult("tuning.recover-")  # no record is this worker's: none may raise
    lines = data.split(b"\n")
    for line in lines[:-1]:  # each with its newline; the last item is what follows the last newline
        if _accepts(replay, line):
            out.kept.append(line + b"\n")
            continue
        at = line.find(RECORD_START, 1)
        while at > 0 and not _accepts(replay, line[at:]):
            at = line.find(RECORD_START, at + 1)
        if at > 0:
            out.dropped.append(line[:at])
            out.kept.append(line[at:] + b"\n")
            out.salvaged += 1
        else:
            out.dropped.append(line + b"\n")
    if lines[-1]:
        out.dropped.append(lines[-1])  # a torn last record
    return out


def _free_name(base: Path) -> Path:
    if not base.exists():
        return base
    n = 2
    while Path(f"{base}.{n}").exists():
        n += 1
    return Path(f"{base}.{n}")


def _fsync_dir(folder: Path) -> None:
    if os.name == "nt":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomically(path: Path, chunks: list[bytes]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".recover", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            for c in chunks:
                f.write(c)
            f.flush()
            os.fsync(f.fileno())
        shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


class RecoveryFailed(RuntimeError):
    """The recovered file does not load with stock Optuna; exit code 1."""


@dataclass
class Recovery:
    path: Path
    split: Split
    backup: Path | None
    torn: Path | None
    studies: dict[str, tuple[int, int]]  # name -> (trials, complete)

    @property
    def trials(self) -> int:
        return sum(n for n, _ in self.studies.values())


def survivors(path: Path) -> dict[str, tuple[int, int]]:
    """Studies and their trials as stock Optuna reads the file."""
    storage = JournalStorage(JournalFileBackend(str(path)))
    out = {}
    for s in storage.get_all_studies():
        ts = storage.get_all_trials(s._study_id, deepcopy=False)
        out[s.study_name] = (len(ts), sum(t.state == TrialState.COMPLETE for t in ts))
    return out


def recover(path: str | os.PathLike) -> Recovery:
    path = Path(os.fspath(path).removeprefix("journal:"))
    if not path.exists():
        raise StorageError(f"{path}: no such journal file")
    if not path.is_file():
        raise StorageError(f"{path}: not a journal file")
    # probed, not asked: os.access says yes to root for places it cannot write (/proc, /sys, a read-only mount)
    if not (can_read(path) and can_append(path) and can_create_in(path.parent)):
        raise StorageError(f"{path}: the file and its folder must be writable")
    backup = torn = None
    with journal_lock(path):
        data = path.read_bytes()
        split = split_records(data)
        if split.dropped:
            backup = _free_name(Path(f"{path}.bak"))
            shutil.copy2(path, backup)
            with open(backup, "rb+") as f:
                os.fsync(f.fileno())
            torn = keep_torn(path, split.dropped)
            _write_atomically(path, split.kept)
    try:
        studies = survivors(path)
    except Exception as exc:  # every kept record replayed above: this is a bug, not bad input
        raise RecoveryFailed(f"{path}: stock Optuna cannot load the recovered file: {exc}") from exc
    return Recovery(path, split, backup, torn, studies)


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m tuning.recover", description=__doc__.splitlines()[0])
    ap.add_argument("log", metavar="LOG", help="the journal file (PATH or journal:PATH)")
    a = ap.parse_args(argv)
    try:
        r = recover(a.log)
    except RecoveryFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    s = r.split
    if not s.dropped:
        print(f"{r.path}: nothing to recover, all {len(s.kept)} records parse")
    else:
        glued = f" ({s.salvaged} cut out of a line after a torn fragment)" if s.salvaged else ""
        n = len(s.dropped)
        print(f"{r.path}: kept {len(s.kept)} records{glued}, dropped {n} damaged record{'s' if n != 1 else ''} "
              f"({s.dropped_bytes} bytes, appended to {r.torn}); the original is in {r.backup}")
    print(f"{len(r.studies)} studies, {r.trials} trials survive (read back with stock Optuna)")
    for name, (n, done) in r.studies.items():
        print(f"  {name}: {n} trials, {done} complete")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, argv)


if __name__ == "__main__":
    raise SystemExit(cli())
