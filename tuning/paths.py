"""Output paths checked before any work starts: a run that ends on an unwritable place wastes the
run, and `fair` would even add trials first. Nothing is left behind here.

Each place is probed, not asked about: `os.access` says yes to root for places that root cannot write
either (/proc, /sys, a read-only mount), and most containers and CI run as root. A place that will be
created or replaced is probed by creating and removing a temporary file in the nearest existing folder;
a file that is appended to, or must stay writable, by opening it for append (no byte written)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from model.errors import InputError


class OutputPathError(InputError):
    """An output path that cannot be written; exit code 2 (bad input)."""


def name_fault(path: str | os.PathLike[str]) -> str | None:
    """Why no file can have this name (the OS calls raise ValueError on it), or None.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    str or None
        'a path cannot hold a NUL byte', or that the name cannot be encoded in the file system's encoding (a lone
        surrogate); None for a name the OS takes.
    """
    text = os.fspath(path)
    if "\0" in text:
        return "a path cannot hold a NUL byte"
    try:
        os.fsencode(text)
    except UnicodeEncodeError:
        return "a path must be encodable in the file system's encoding"
    return None


def can_create_in(folder: Path) -> bool:
    """A file can be created in `folder`: a temporary one is created there and removed at once.

    Parameters
    ----------
    folder : pathlib.Path
        An existing folder.

    Returns
    -------
    bool
        False if the folder refuses a new file (whoever the user is, root included).
    """
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".probe-", suffix=".tmp")
    except (OSError, ValueError):  # ValueError: a NUL byte in the name
        return False
    os.close(fd)
    try:
        os.unlink(tmp)
    except OSError:  # created but not removable: not a place we can replace files in
        return False
    return True


def _can_open(path: Path, flags: int) -> bool:
    # O_NONBLOCK: a FIFO without a reader fails at once instead of blocking; no byte is read or written
    try:
        fd = os.open(path, flags | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except (OSError, ValueError):
        return False
    os.close(fd)
    return True


def can_append(path: Path) -> bool:
    """The existing file `path` opens for append (nothing is written).

    Parameters
    ----------
    path : pathlib.Path
        An existing file.

    Returns
    -------
    bool
    """
    return _can_open(path, os.O_WRONLY | os.O_APPEND)


def can_read(path: Path) -> bool:
    """The existing file `path` opens for reading (nothing is read).

    Parameters
    ----------
    path : pathlib.Path
        An existing file.

    Returns
    -------
    bool
    """
    return _can_open(path, os.O_RDONLY)


def nearest_existing(path: Path) -> Path:
    """`path` or its nearest ancestor that exists (the current folder for a relative path's last resort).

    Parameters
    ----------
    path : pathlib.Path

    Returns
    -------
    pathlib.Path
    """
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def _refuse_bad_name(path: Path, flag: str, error: type[InputError] = OutputPathError) -> None:
    fault = name_fault(path)
    if fault:
        raise error(f"{flag}: cannot create {os.fspath(path)!r} ({fault})", names=(flag,))


def _folder(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def check_output_file(path: str | os.PathLike[str] | None, flag: str, *, error: type[InputError] = OutputPathError,
                      appended: bool = False) -> None:
    """A file we will write (atomically, creating its folders): it must be a writable file, or creatable.

    Parameters
    ----------
    path : str or os.PathLike or None
        The file; None: nothing to check.
    flag : str
        The field or flag that gave it, first in the message (and the error's `names`).
    error : type of InputError
        What to raise (a storage raises its StorageError).
    appended : bool
        An existing file is appended to in place (a journal, whose lock files go beside it), not replaced
        through a temporary file: the messages say so.

    Raises
    ------
    OutputPathError
        If the file, or the folder it is replaced or created in, cannot be written.
    """
    if path is None:
        return
    path = Path(path)
    _refuse_bad_name(path, flag, error)
    try:
        if path.exists():
            if path.is_dir() or not can_append(path):  # opened for append, nothing written
                raise error(f"{flag}: {path} is not a writable file", names=(flag,))
            if not can_create_in(_folder(path)):  # replaced through a temporary file beside it, or its lock files
                how = "write" if appended else "replace"
                raise error(f"{flag}: cannot {how} {path} (its folder is not writable)", names=(flag,))
            return
        probe = nearest_existing(_folder(path))  # the nearest existing ancestor must let us create the folders
        if not probe.is_dir() or not can_create_in(probe):
            what = "is not writable" if appended else "is not a writable folder"
            raise error(f"{flag}: cannot create {path} ({probe} {what})", names=(flag,))
    except OSError as exc:  # stat itself fails: a folder we may not search, a name too long
        raise error(f"{flag}: cannot write {path} ({exc.strerror})", names=(flag,)) from None


def check_output_dir(path: str | os.PathLike[str] | None, flag: str) -> None:
    """A folder we will write files into (created if needed).

    Parameters
    ----------
    path : str or os.PathLike or None
        The folder; None: nothing to check.
    flag : str
        The field or flag that gave it, first in the message (and the error's `names`).

    Raises
    ------
    OutputPathError
        If the folder, or the nearest existing folder it is created in, cannot be written.
    """
    if path is None:
        return
    path = Path(path)
    _refuse_bad_name(path, flag)
    try:
        if path.exists():
            if not path.is_dir() or not can_create_in(path):
                raise OutputPathError(f"{flag}: {path} is not a writable folder", names=(flag,))
            return
        probe = nearest_existing(path)
        if not probe.is_dir() or not can_create_in(probe):
            raise OutputPathError(f"{flag}: cannot create {path} ({probe} is not a writable folder)", names=(flag,))
    except OSError as exc:  # stat itself fails: a folder we may not search, a name too long
        raise OutputPathError(f"{flag}: cannot write {path} ({exc.strerror})", names=(flag,)) from None
