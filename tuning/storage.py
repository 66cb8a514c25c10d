"""Optuna storages from a URL, checked before anything is created.

- default: a journal file `runs/optuna-journal.log` (JournalStorage over a file,
  safe for several processes, unlike SQLite);
- `journal:PATH` or a path ending in `.log`: a journal file there;
- `sqlite:///PATH`, `postgresql://...`: Optuna's RDB storage.

Journal files (`JournalFile`):

- Locking. Every append holds Optuna's own lock, the `<log>.lock` symlink of
  JournalFileSymlinkLock (JournalFileOpenLock on Windows, which creates the same
  path, so the two exclude each other): stock Optuna writers, optuna-dashboard and
  the `optuna` CLI wait for the tool's writers and the other way round. Around it,
  where fcntl exists, the tool's writers first take a flock(2) on `<log>.flock`:
  among themselves the kernel hands that over at once, so the symlink lock, which
  is polled, is in the tool's own runs almost always free when a writer asks for
  it. Without fcntl (Windows) the tool's writers take Optuna's lock alone.
- Torn tails. A crash or a full disk during a write can leave a last record
  without its newline. Stock Optuna's reader skips such a line, but the next append
  glued onto it makes the file unreadable for every client. Here the tail is
  checked on open and, under the lock, before every append: one that does not end
  in a newline is cut back to the last complete record, the dropped bytes go to
  `<log>.torn` (one piece per line) and a one-line warning says how many. A write
  that fails half-way (ENOSPC) is rolled back at once. A file already broken in
  the middle: `python -m tuning.recover LOG`.
- No fsync per record, and that is still right with the tail repaired. fsync
  guards only against an OS crash or a power cut: a killed or crashed worker loses
  nothing that was handed to the kernel. After an OS crash the file may lack its
  last seconds of records (the kernel's writeback interval) and may end in a torn
  record or a zero-filled block; the repair cuts that tail, so the study stays
  readable and loses only the trials of those seconds, which the next run redoes
  (`--total N` tops the study up to N). The remaining case, a hole before the end
  on a file system that does not write appended data in order, is what
  `tuning.recover` is for. Against that, an fsync per record (a trial writes
  about 35) under the lock puts every writer behind the disk: 2.2 ms against
  0.05 ms per append here, and the 200-trial scenario-2 study ran at a third of
  the speed (8 against 22 trials/s with one worker, 12 against 21 with two;
  medians of five runs on a busy 2-core machine). The repair itself, which runs
  rarely, fsyncs `<log>.torn` before it cuts anything, and `tuning.recover`
  fsyncs what it writes.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: Optuna's own lock alone
    fcntl = None

import optuna
from optuna.storages import JournalStorage, RDBStorage
from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock, JournalFileSymlinkLock

from model.errors import InputError, RunError, RunWarning

DEFAULT_STORAGE = "journal:runs/optuna-journal.log"
TORN_SUFFIX = ".torn"
FLOCK_SUFFIX = ".flock"
_CHUNK = 1 << 16


class StorageUnavailable(RunError):
    """A storage that parses but cannot be opened (a server that cannot be reached, bad credentials):
    a run-time failure, exit code 1."""


class StorageError(InputError):
    """A storage URL that is not supported, or a file that cannot be created, read or written:
    the --storage flag is at fault; exit code 2 (a ValueError). A server that cannot be reached
    is StorageUnavailable instead (exit code 1)."""


class _WaitingLock:
    """acquire() for Optuna's own lock classes; the lock file and release() stay theirs.

    Optuna's acquire() backs off to 1 s between tries and judges a holder by stat()
    through the link: when the holder gave a relative path with a folder in it (the
    `optuna` CLI or optuna-dashboard given `runs/x.log`), the link dangles, the waiter
    spins without sleeping, and if that holder died it spins for ever. Here: back-off
    up to 50 ms, and a lock file (the same inode and time) older than the grace period
    is taken over.
    """

    MAX_SLEEP = 0.05
    _lock_file: str
    grace_period: int | None

    def _create(self) -> None:
        raise NotImplementedError

    def acquire(self) -> bool:
        sleep, seen, since = 0.001, None, time.monotonic()
        while True:
            try:
                self._create()
                return True
            except FileExistsError:
                pass
            except PermissionError:  # Windows: the lock file is being deleted
                if os.name != "nt":
                    raise
            try:
                st = os.lstat(self._lock_file)
            except FileNotFoundError:
                continue  # released meanwhile
            if (st.st_ino, st.st_mtime_ns) != seen:
                seen, since = (st.st_ino, st.st_mtime_ns), time.monotonic()
            elif self.grace_period is not None and time.monotonic() - since > self.grace_period:
                _warn(f"{self._lock_file} held for over {self.grace_period} s: taking it over")
                with contextlib.suppress(RuntimeError):
                    self.release()
                seen, sleep = None, 0.001
                continue
            time.sleep(sleep)
            sleep = min(2 * sleep, self.MAX_SLEEP)


class SymlinkLock(_WaitingLock, JournalFileSymlinkLock):
    """Optuna's JournalFileSymlinkLock (`<log>.lock`, a symlink), waiting as above."""

    def _create(self) -> None:
        os.symlink(self._lock_target_file, self._lock_file)


class OpenLock(_WaitingLock, JournalFileOpenLock):
    """Optuna's JournalFileOpenLock (`<log>.lock`, a file made with O_EXCL), waiting as above."""

    def _create(self) -> None:
        os.close(os.open(self._lock_file, os.O_CREAT | os.O_EXCL | os.O_WRONLY))


class JournalLock:
    """The lock of one journal file: flock(2) on `<log>.flock` (where fcntl exists), then
    Optuna's lock on `<log>.lock`; released in the reverse order.

    The flock orders the tool's writers among themselves (and excludes writers of
    earlier versions of the tool, which took only the flock); Optuna's lock excludes
    stock Optuna writers. The path is taken absolute: the symlink points at it, and
    stock waiters stat() through the link to judge whether the holder is alive.
    """

    def __init__(self, file_path: str | os.PathLike, grace_period: int | None = 30) -> None:
        path = os.path.abspath(os.fspath(file_path))
        self.flock_path = path + FLOCK_SUFFIX
        lock_cls = OpenLock if os.name == "nt" else SymlinkLock
        self.optuna_lock = lock_cls(path, grace_period=grace_period)
        self._fd: int | None = None

    def acquire(self) -> bool:
        if fcntl is not None:
            fd = os.open(self.flock_path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
            except BaseException:
                os.close(fd)
                raise
            self._fd = fd
        try:
            self.optuna_lock.acquire()
        except BaseException:
            self._release_flock()
            raise
        return True

    def release(self) -> None:
        try:
            self.optuna_lock.release()
        finally:
            self._release_flock()

    def _release_flock(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    def __enter__(self) -> JournalLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _warn(msg: str) -> None:
    warnings.warn(msg, RunWarning, stacklevel=3)


def keep_torn(path: str | os.PathLike, pieces: list[bytes]) -> Path:
    """Append dropped pieces to `<log>.torn`, one per line, and fsync them."""
    torn = Path(os.fspath(path) + TORN_SUFFIX)
    with open(torn, "ab") as f:
        for p in pieces:
            f.write(p + (b"" if p.endswith(b"\n") else b"\n"))
        f.flush()
        os.fsync(f.fileno())
    return torn


def _complete_length(fd: int, size: int) -> int:
    """Bytes up to and including the last newline of the file behind fd (0 if none)."""
    end = size
    while end > 0:
        start = max(0, end - _CHUNK)
        os.lseek(fd, start, os.SEEK_SET)
        block = os.read(fd, end - start)
        i = block.rfind(b"\n")
        if i >= 0:
            return start + i + 1
        end = start
    return 0


def _repair_fd(fd: int, path: str) -> int:
    """With the lock held: cut a tail that does not end in a newline. Returns the file's size."""
    size = os.fstat(fd).st_size
    if size == 0:
        return 0
    os.lseek(fd, size - 1, os.SEEK_SET)
    if os.read(fd, 1) == b"\n":
        return size
    keep = _complete_length(fd, size)
    os.lseek(fd, keep, os.SEEK_SET)
    piece = b""
    while len(piece) < size - keep:
        block = os.read(fd, size - keep - len(piece))
        if not block:
            break
        piece += block
    torn = keep_torn(path, [piece])
    os.ftruncate(fd, keep)
    _warn(f"{path}: cut a torn last record ({size - keep} bytes without a newline), kept in {torn}")
    return keep


def _open_rw(path: str) -> int:
    return os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT | getattr(os, "O_BINARY", 0), 0o666)


def tail_is_torn(path: str | os.PathLike) -> bool:
    """True when the file is not empty and does not end in a newline (no lock: a hint only)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return False
            f.seek(-1, os.SEEK_END)
            return f.read(1) != b"\n"
    except OSError:
        return False


def repair_tail(path: str | os.PathLike, lock: JournalLock | None = None) -> bool:
    """Cut a torn last record (under the lock). Returns True when something was cut."""
    path = os.fspath(path)
    if not tail_is_torn(path):
        return False
    with lock or JournalLock(path):
        fd = _open_rw(path)
        try:
            before = os.fstat(fd).st_size
            return _repair_fd(fd, path) != before
        finally:
            os.close(fd)


class JournalFile(JournalFileBackend):
    """Optuna's journal file with the shared lock (see the module docstring), a torn tail
    repaired on open and before every append, and no fsync per record."""

    def __init__(self, file_path: str, repair: bool = True) -> None:
        super().__init__(file_path, lock_obj=JournalLock(file_path))
        if repair:
            try:
                repair_tail(self._file_path, self._lock)
            except OSError as exc:  # a read-only file or folder: the stock reader skips the tail anyway
                _warn(f"{self._file_path}: the torn last record was not cut ({exc})")

    def append_logs(self, logs) -> None:
        data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs) + "\n").encode("utf-8")
        with self._lock:
            fd = _open_rw(self._file_path)
            try:
                size = _repair_fd(fd, self._file_path)
                try:
                    view = memoryview(data)
                    while view:
                        view = view[os.write(fd, view):]
                except BaseException:
                    with contextlib.suppress(OSError):  # a full disk: no half record stays behind
                        os.ftruncate(fd, size)
                    raise
            finally:
                os.close(fd)


FlockJournalFile = JournalFile  # the former name


def is_journal(url: str) -> bool:
    return url.startswith("journal:") or url.endswith(".log")


def _check_writable_file(path: Path, what: str) -> None:
    parent = path.parent if str(path.parent) else Path(".")
    if path.exists():
        if path.is_dir() or not os.access(path, os.W_OK):
            raise StorageError(f"{what}: {path} is not a writable file", names=(what,))
        return
    probe = parent
    while not probe.exists():  # the nearest existing ancestor must let us create the folders
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise StorageError(f"{what}: cannot create {path} ({probe} is not writable)", names=(what,))


def _check_existing_file(path: Path, what: str) -> None:
    if not path.exists():
        raise StorageError(f"{what}: {path} does not exist", names=(what,))
    if path.is_dir() or not os.access(path, os.R_OK):
        raise StorageError(f"{what}: {path} is not a readable file", names=(what,))


def storage_path(url: str) -> Path | None:
    """The file behind a journal or SQLite URL (None for a server)."""
    if is_journal(url):
        return Path(url.removeprefix("journal:"))
    if url.startswith("sqlite:///"):
        return Path(url.removeprefix("sqlite:///"))
    return None


def check_storage(url: str, create: bool = True) -> None:
    """Validate without creating anything; with create=False the file must exist already."""
    path = storage_path(url)
    if path is not None:
        (_check_writable_file if create else _check_existing_file)(path, "storage")
    elif url.startswith(("postgresql", "mysql")):
        pass  # reachability is checked on open
    else:
        raise StorageError(
            f"storage: unsupported URL {url!r} (expected journal:PATH, PATH.log, sqlite:///PATH or postgresql://...)",
            names=("storage",))


def open_storage(url: str, heartbeat_interval: int | None = None, grace_period: int | None = None,
                 create: bool = True):
    """Open and return an Optuna storage. create=True creates the file and its folder if
    needed (and cuts a torn journal tail); create=False, for commands that only read,
    raises StorageError when the journal or SQLite file does not exist and changes
    nothing on disk."""
    check_storage(url, create)
    try:
        if is_journal(url):
            path = Path(url.removeprefix("journal:"))
            if create:
                path.parent.mkdir(parents=True, exist_ok=True)
            return JournalStorage(JournalFile(str(path), repair=create))
        if url.startswith("sqlite:///") and create:
            Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        kw = {}
        if heartbeat_interval:
            kw = {"heartbeat_interval": heartbeat_interval, "grace_period": grace_period}
        return RDBStorage(url, **kw)
    except StorageError:
        raise
    except OSError as exc:
        if storage_path(url) is not None:  # a file we cannot create or open: the path is the bad input
            raise StorageError(f"storage: cannot open {url!r}: {exc}", names=("storage",)) from None
        raise StorageUnavailable(f"storage: cannot open {url!r}: {exc}", names=("storage",)) from None
    except Exception as exc:  # sqlalchemy / driver errors: unreachable server, bad credentials, not a journal
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise StorageUnavailable(f"storage: cannot open {url!r}: {msg}", names=("storage",)) from None


def client_commands(url: str, study_name: str) -> list[str]:
    """Commands that open the storage in Optuna's own clients: optuna-dashboard and the
    `optuna` CLI (neither accepts the tool's `journal:` prefix). File paths are made absolute:
    the commands then work from any folder, and Optuna's lock link is not left dangling."""
    name = shlex.quote(study_name)
    if is_journal(url):
        path = shlex.quote(os.path.abspath(url.removeprefix("journal:")))
        return [f"optuna-dashboard {path}",
                f"optuna trials --storage {path} --storage-class JournalFileBackend --study-name {name}"]
    if url.startswith("sqlite:///") and not url.startswith("sqlite:////") and url != "sqlite:///:memory:":
        url = "sqlite:///" + os.path.abspath(url.removeprefix("sqlite:///"))
    u = shlex.quote(url)
    return [f"optuna-dashboard {u}", f"optuna trials --storage {u} --study-name {name}"]


@contextlib.contextmanager
def journal_lock(path: str | os.PathLike) -> Iterator[JournalLock]:
    """Hold the journal's lock (the tool's writers and stock Optuna writers wait)."""
    with JournalLock(path) as lock:
        yield lock


def study_names(storage) -> list[str]:
    return [s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)]
