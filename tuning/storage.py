"""Optuna storages from a URL, checked before anything is created.

- default: a journal file `runs/optuna-journal.log` (JournalStorage over a file,
  safe for several processes, unlike SQLite);
- `journal:PATH` or a path ending in `.log`: a journal file there;
- `sqlite:///PATH`, `postgresql://...`: Optuna's RDB storage.

A URL is shown (messages, log lines, the client commands, exported YAML) only through
`display_url`, which masks its password; the commands take `--storage` from
$DELTA_STORAGE when the flag is not given (`storage_default`), so that a URL with a
password stays out of the shell's history. `tune()` never reads the variable.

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
import logging
import os
import re
import shlex
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import unquote

try:
    import fcntl
except ImportError:  # Windows: Optuna's own lock alone
    fcntl = None

import optuna
from optuna.storages import JournalStorage, RDBStorage
from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock, JournalFileSymlinkLock

from model.errors import InputError, RunError, RunWarning
from model.interrupt import interruptible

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
            self._take_over_a_dead_writers_lock()
        try:
            self.optuna_lock.acquire()
        except BaseException:
            self._release_flock()
            raise
        self._record(self._lock_id())
        return True

    def release(self) -> None:
        try:
            self._record(None)
            self.optuna_lock.release()
        finally:
            self._release_flock()

    # A tool writer records the identity of the lock file it made in the flock file while it holds both. A later
    # holder of the flock that finds that same lock file knows its maker is gone (its flock was freed with its
    # process, and a live writer holds the flock as long as the lock file): it removes it at once instead of
    # waiting the grace period. A stock writer's lock file is another file: it is waited for as before.
    def _lock_id(self) -> str | None:
        try:
            st = os.lstat(self.optuna_lock._lock_file)
        except OSError:
            return None
        return f"{st.st_ino} {st.st_mtime_ns}"

    def _record(self, lock_id: str | None) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):  # a record is a shortcut, never needed for safety
            os.ftruncate(self._fd, 0)
            if lock_id:
                os.pwrite(self._fd, lock_id.encode(), 0)

    def _take_over_a_dead_writers_lock(self) -> None:
        try:
            recorded = os.pread(self._fd, 64, 0).decode(errors="replace").strip()
        except OSError:
            return
        if recorded and recorded == self._lock_id():
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.optuna_lock._lock_file)
            _warn(f"{self.optuna_lock._lock_file} was left by a writer of this tool that died holding it: taken "
                  "over")
        if recorded:
            self._record(None)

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


@contextlib.contextmanager
def held_at_warning(logger: str) -> Iterator[None]:
    """Optuna's storages log a study's creation at INFO, Optuna's default verbosity. Only that one logger is held
    at WARNING for the call (Optuna's own verbosity, the level of its root logger, is never touched)."""
    lg = logging.getLogger(logger)
    old = lg.level
    lg.setLevel(logging.WARNING)
    try:
        yield
    finally:
        lg.setLevel(old)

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
                interruptible(repair_tail, self._file_path, self._lock)
            except OSError as exc:  # a read-only file or folder: the stock reader skips the tail anyway
                _warn(f"{self._file_path}: the torn last record was not cut ({exc})")

    def append_logs(self, logs) -> None:
        data = ("\n".join(json.dumps(log, separators=(",", ":")) for log in logs) + "\n").encode("utf-8")
        # whole or not at all, the lock released: a Ctrl-C meanwhile (no handler: a notebook's) is raised after
        interruptible(self._append, data)

    def _append(self, data: bytes) -> None:
        with self._lock:
            fd = _open_rw(self._file_path)
            try:
                size = _repair_fd(fd, self._file_path)
                try:
                    view = memoryview(data)
                    while view:
                        view = view[os.write(fd, view):]
                except BaseException as exc:
                    with contextlib.suppress(OSError):  # a full disk: no half record stays behind
                        os.ftruncate(fd, size)
                    if isinstance(exc, OSError) and exc.filename is None:  # os.write names no file: say which
                        raise OSError(exc.errno, exc.strerror, self._file_path) from None
                    raise
            finally:
                os.close(fd)


FlockJournalFile = JournalFile  # the former name


def is_journal(url: str) -> bool:
    return url.startswith("journal:") or url.endswith(".log")


def _check_writable_file(path: Path, what: str) -> None:
    # probed, not asked (tuning.paths): os.access says yes to root for /proc and /sys
    from .paths import check_output_file

    check_output_file(path, what, error=StorageError, appended=True)


def _check_existing_file(path: Path, what: str) -> None:
    from .paths import can_read, name_fault  # opened, not asked: os.access says yes to root

    if fault := name_fault(path):
        raise StorageError(f"{what}: {str(path)!r} does not exist ({fault})", names=(what,))
    try:
        if not path.exists():
            raise StorageError(f"{what}: {path} does not exist", names=(what,))
        if path.is_dir() or not can_read(path):
            raise StorageError(f"{what}: {path} is not a readable file", names=(what,))
    except OSError as exc:  # stat itself fails: a folder we may not search, a name too long
        raise StorageError(f"{what}: cannot read {path} ({exc.strerror})", names=(what,)) from None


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
            f"storage: unsupported URL {display_url(url)!r} (expected journal:PATH, PATH.log, sqlite:///PATH or "
            "postgresql://...)", names=("storage",))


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
        msg = hide_password(exc, url)  # a driver's message may quote the URL
        if storage_path(url) is not None:  # a file we cannot create or open: the path is the bad input
            raise StorageError(f"storage: cannot open {display_url(url)!r}: {msg}", names=("storage",)) from None
        raise StorageUnavailable(f"storage: cannot open {display_url(url)!r}: {msg}", names=("storage",)) from None
    except Exception as exc:  # sqlalchemy / driver errors: unreachable server, bad credentials, not a journal
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise StorageUnavailable(f"storage: cannot open {display_url(url)!r}: {hide_password(msg, url)}",
                                 names=("storage",)) from None


def client_commands(url: str, study_name: str) -> list[str]:
    """Commands that open the storage in Optuna's own clients: optuna-dashboard and the
    `optuna` CLI (neither accepts the tool's `journal:` prefix). File paths are made absolute:
    the commands then work from any folder, and Optuna's lock link is not left dangling. A
    server's URL is given without its password (`url_without_password`; `PASSWORD_HINT` says
    how the clients get it)."""
    name = shlex.quote(study_name)
    if is_journal(url):
        path = shlex.quote(os.path.abspath(url.removeprefix("journal:")))
        return [f"optuna-dashboard {path}",
                f"optuna trials --storage {path} --storage-class JournalFileBackend --study-name {name}"]
    if url.startswith("sqlite:///") and not url.startswith("sqlite:////") and url != "sqlite:///:memory:":
        url = "sqlite:///" + os.path.abspath(url.removeprefix("sqlite:///"))
    u = shlex.quote(url_without_password(url))
    return [f"optuna-dashboard {u}", f"optuna trials --storage {u} --study-name {name}"]


@contextlib.contextmanager
def journal_lock(path: str | os.PathLike) -> Iterator[JournalLock]:
    """Hold the journal's lock (the tool's writers and stock Optuna writers wait)."""
    with JournalLock(path) as lock:
        yield lock


def study_names(storage) -> list[str]:
    return [s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)]


# --- storage URLs as shown to people: never with their password -------------------------------------------------

STORAGE_ENV = "DELTA_STORAGE"  # the commands' --storage when the flag is not given (tune() never reads it)
MASK = "***"  # what SQLAlchemy's render_as_string(hide_password=True) puts in the password's place
PASSWORD_HINT = "(password: set PGPASSWORD or ~/.pgpass, or name a service file entry; the URL's own is not shown)"
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")
_QUERY_PASSWORD = re.compile(r"(?i)([?&;]password=)[^&#]*")


def storage_default(default: str) -> str:
    """A command's --storage default, read when its parser is built: the flag, when given, wins over it.

    Parameters
    ----------
    default : str
        The command's own default URL.

    Returns
    -------
    str
        $DELTA_STORAGE when it is set and not empty, else `default`.
    """
    return os.environ.get(STORAGE_ENV) or default


def storage_help(text: str, default: str) -> str:
    """The help of a command's --storage.

    Parameters
    ----------
    text : str
        What the storage is for.
    default : str
        The command's own default URL.

    Returns
    -------
    str
        `text`, then where the default comes from. The variable's value is never shown: it may hold a password.
    """
    return f"{text} (default: ${STORAGE_ENV} if set, else {default}; the flag wins over the variable)"


def _own_password_span(text: str) -> tuple[int, int] | None:
    """Where the password is in scheme://user:PASSWORD@host..., read without SQLAlchemy: from after 'user:' to the
    last '@' (a password may hold '@', '/' or '?'; masking too much shows less, never a secret). Without an '@',
    what follows 'user:' up to the path is taken as a password unless it is a port number."""
    m = _SCHEME.match(text)
    if m is None:
        return None
    start = m.end()
    user_end = start
    while user_end < len(text) and text[user_end] not in ":@/?#":
        user_end += 1
    if user_end >= len(text) or text[user_end] != ":":
        return None
    at = text.rfind("@", user_end)
    if at >= 0:
        return user_end + 1, at
    end = user_end + 1
    while end < len(text) and text[end] not in "/?#":
        end += 1
    return None if text[user_end + 1:end].isdigit() else (user_end + 1, end)


def _text(url) -> str:
    if isinstance(url, bytes | bytearray):
        return bytes(url).decode("utf-8", "replace")
    return url if isinstance(url, str) else str(url)


def _render(url, mask: str | None) -> str:
    text = _text(url)
    if _SCHEME.match(text) is None:  # journal:PATH, a path: no credentials
        return text
    out = None
    if text[_SCHEME.match(text).end():].count("@") <= 1:  # several '@': SQLAlchemy takes the first, leaving
        try:                                                # the rest of the password in the host
            from sqlalchemy.engine import make_url

            u = make_url(text)
            if u.password is None:
                out = text
            elif mask is None:
                out = u._replace(password=None).render_as_string(hide_password=False)  # set() keeps a None
            else:
                out = u.render_as_string(hide_password=True)  # its mask is MASK
        except Exception:  # not a URL SQLAlchemy reads: masked by hand below
            out = None
    if out is None:
        out = text
        span = _own_password_span(text)
        if span is not None:
            a, b = span
            out = text[:a - 1] + text[b:] if mask is None else text[:a] + mask + text[b:]
    if mask is None:  # a password given as a query parameter (libpq takes one): left out
        out = re.sub(r"(?i)([?&;])password=[^&#]*(&|$)", lambda m: m.group(1) if m.group(2) else "", out)
        return out.rstrip("?&;")
    return _QUERY_PASSWORD.sub(lambda m: m.group(1) + mask, out)


def display_url(url) -> str:
    """A storage URL as every message, log line, printed line and exported file shows it: its password masked
    ('postgresql://tuner:***@host/db', as SQLAlchemy's `make_url(url).render_as_string(hide_password=True)`
    does), a `password=` query parameter too. URLs without credentials come back unchanged.

    Parameters
    ----------
    url : str
        Any storage URL (journal:PATH, sqlite:///PATH, postgresql://...), or anything else: URLs SQLAlchemy
        cannot parse are masked by hand from after 'user:' to the last '@'.

    Returns
    -------
    str
        The URL without its password. Never raises.
    """
    try:
        return _render(url, MASK)
    except Exception:  # whatever it is, no message may fail on it, nor show it
        return "<storage URL>"


def url_without_password(url) -> str:
    """The URL with its password left out: what a client command (optuna-dashboard, `optuna`) is given, libpq then
    taking the password from PGPASSWORD, ~/.pgpass or a service file.

    Parameters
    ----------
    url : str
        Any storage URL, or anything else.

    Returns
    -------
    str
        'postgresql://tuner@host/db' for 'postgresql://tuner:PASSWORD@host/db' (a `password=` query parameter left
        out too); a URL without a password unchanged. Never raises.
    """
    try:
        return _render(url, None)
    except Exception:
        return "<storage URL>"


def has_password(url) -> bool:
    """Whether a URL holds a password.

    Parameters
    ----------
    url : str
        Any storage URL, or anything else.

    Returns
    -------
    bool
        True when `display_url` masks something (the user part's password or a `password=` query parameter).
        Never raises.
    """
    try:
        return display_url(url) != _text(url)
    except Exception:
        return True


def _secrets(url) -> list[str]:
    """The password of a URL in every form a message may quote it in (as written, percent-decoded, repr'd)."""
    text = _text(url)
    found = set()
    span = _own_password_span(text)
    if span is not None:  # and its pieces: a reader that stops at the first '@' puts the rest into the host
        found.add(text[span[0]:span[1]])
        found.update(re.split(r"[@/:?#]", text[span[0]:span[1]]))
    with contextlib.suppress(Exception):
        from sqlalchemy.engine import make_url

        pw = make_url(text).password
        if pw:
            found.add(str(pw))
    found.update(m.group(0).split("=", 1)[1] for m in _QUERY_PASSWORD.finditer(text))
    found |= {unquote(s) for s in found}
    found |= {repr(s)[1:-1] for s in found}  # as a repr() quotes it
    return sorted((s for s in found if len(s) >= 3), key=len, reverse=True)  # shorter: not told from text


def hide_password(text: str, url) -> str:
    """A message about a storage (a driver's error, which may quote the URL or its password) safe to show.

    Parameters
    ----------
    text : str
        The message.
    url : str
        The storage URL it is about.

    Returns
    -------
    str
        `text` with the URL as `display_url` shows it and the password (as written, percent-decoded, as repr()
        quotes it, and its pieces of 3 characters or more) masked wherever else it appears. Never raises.
    """
    try:
        text = str(text)
        raw = _text(url)
        if raw:
            text = text.replace(raw, display_url(raw))
        for s in _secrets(raw):
            text = text.replace(s, MASK)
        return text
    except Exception:
        return "<message withheld: it may hold a password>"
