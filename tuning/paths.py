"""Output paths checked before any work starts: a run that ends on an unwritable place wastes the
run, and `fair` would even add trials first. Nothing is created here."""

from __future__ import annotations

import os
from pathlib import Path

from model.errors import InputError


class OutputPathError(InputError):
    """An output path that cannot be written; exit code 2 (bad input)."""


def _nearest_existing(path: Path) -> Path:
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def check_output_file(path: str | os.PathLike[str] | None, flag: str) -> None:
    """A file we will write (atomically, creating its folders): it must be a writable file, or creatable."""
    if path is None:
        return
    path = Path(path)
    if path.exists():
        if path.is_dir() or not os.access(path, os.W_OK):
            raise OutputPathError(f"{flag}: {path} is not a writable file", names=(flag,))
        if not os.access(path.parent if str(path.parent) else Path("."), os.W_OK | os.X_OK):
            raise OutputPathError(f"{flag}: cannot replace {path} (its folder is not writable)")
        return
    probe = _nearest_existing(path.parent if str(path.parent) else Path("."))
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise OutputPathError(f"{flag}: cannot create {path} ({probe} is not a writable folder)")


def check_output_dir(path: str | os.PathLike[str] | None, flag: str) -> None:
    """A folder we will write files into (created if needed)."""
    if path is None:
        return
    path = Path(path)
    if path.exists():
        if not path.is_dir() or not os.access(path, os.W_OK | os.X_OK):
            raise OutputPathError(f"{flag}: {path} is not a writable folder", names=(flag,))
        return
    probe = _nearest_existing(path)
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise OutputPathError(f"{flag}: cannot create {path} ({probe} is not a writable folder)")
