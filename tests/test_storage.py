"""Journal files that survive anything: torn tails, stock Optuna writers, users' own clients.

- A torn last record (a crash or a full disk mid-write) is cut back on open and, under the
  lock, before every append; the dropped bytes go to `<log>.torn`. A write that fails half-way
  is rolled back.
- The tool's writers hold Optuna's own `<log>.lock`: a stock Optuna writer and the tool's
  workers appending to one file lose nothing (the stress test, with a torn tail midway).
- `python -m tuning.recover LOG` brings back a journal that an append onto a torn record broke.
- `open_storage(..., create=False)` creates nothing; `client_commands` gives commands that work.

The new names are looked up inside the tests (`tuning.storage` as a module), so that each test
fails on its own against a storage module without them.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import multiprocessing as mp
import os
import shlex
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import optuna
import pytest
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend, JournalFileSymlinkLock
from optuna.trial import TrialState

import tuning.storage as ts
from model.errors import RunWarning

optuna.logging.set_verbosity(optuna.logging.ERROR)
posix_only = pytest.mark.skipif(os.name == "nt", reason="POSIX file semantics (fork, rlimit)")

# the start of a record whose writer died mid-write: no newline, not JSON
FRAGMENT = b'{"op_code":9,"worker_id":"dead-1","trial_id":2,"user_attr":{"heartbeat":17'


def stock(path) -> JournalStorage:
    return JournalStorage(JournalFileBackend(str(path)))


def stock_trials(path, study: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name=study, storage=stock(path)).get_trials(deepcopy=False)


def fill(url: str, study: str, n: int, seed: int = 0) -> optuna.Study:
    s = optuna.create_study(study_name=study, storage=ts.open_storage(url),
                            sampler=optuna.samplers.RandomSampler(seed))
    s.optimize(lambda t: t.suggest_float("x", 0, 1) + t.suggest_int("k", 0, 3), n_trials=n)
    return s


def all_lines_parse(path) -> list[dict]:
    data = Path(path).read_bytes()
    assert data.endswith(b"\n")
    recs = [json.loads(line) for line in data.split(b"\n")[:-1]]
    assert len(list(JournalFileBackend(str(path)).read_logs(0))) == len(recs)  # stock reads every line
    return recs


# ------------------------------------------------------------------ torn tails


def run_warnings(seen) -> list[str]:
    """The RunWarnings' messages (a library warns; the commands print each as one line)."""
    return [str(w.message) for w in seen if issubclass(w.category, RunWarning)]


def test_torn_tail_is_cut_on_open(tmp_path, capfd):
    log = tmp_path / "j.log"
    fill(f"journal:{log}", "a", 3)
    good = log.read_bytes()
    with open(log, "ab") as f:
        f.write(FRAGMENT)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        ts.open_storage(f"journal:{log}")  # opening alone repairs
    assert log.read_bytes() == good
    assert (tmp_path / "j.log.torn").read_bytes() == FRAGMENT + b"\n"
    said = run_warnings(seen)
    assert len(said) == 1 and f"{len(FRAGMENT)} bytes" in said[0] and "j.log.torn" in said[0], said
    assert "\n" not in said[0] and capfd.readouterr().err == ""  # one line, and the library prints nothing


def test_torn_tail_is_cut_before_an_append(tmp_path, capfd):
    """The storage is already open when another writer dies mid-record; the next append of the
    tool must not glue its record onto the fragment (what broke studies for every client)."""
    log = tmp_path / "j.log"
    study = fill(f"journal:{log}", "a", 2)
    with open(log, "ab") as f:
        f.write(FRAGMENT)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)  # appends through the open storage
        fill(f"journal:{log}", "b", 1)  # and one more writer after it
    all_lines_parse(log)
    assert len(stock_trials(log, "a")) == 4 and len(stock_trials(log, "b")) == 1
    assert (tmp_path / "j.log.torn").read_bytes() == FRAGMENT + b"\n"
    assert sum("torn last record" in m for m in run_warnings(seen)) == 1


@posix_only
def test_a_write_that_fails_half_way_leaves_no_half_record(tmp_path, cli_env):
    """A full disk mid-write (here a file-size limit: the first write is short, the next fails)."""
    log = tmp_path / "j.log"
    code = textwrap.dedent("""
        import os, resource, signal, sys
        import optuna
        from tuning.storage import open_storage
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        path = sys.argv[1]
        study = optuna.create_study(study_name="f", storage=open_storage("journal:" + path))
        size = os.path.getsize(path)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size + 40, resource.RLIM_INFINITY))
        try:
            study.set_user_attr("big", "x" * 1000)
            print("no error")
        except OSError as exc:
            print("OSError", exc.errno)
        resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        print(os.path.getsize(path) - size)
    """)
    r = subprocess.run([sys.executable, "-c", code, str(log)], capture_output=True, text=True, env=cli_env,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.split()
    assert lines[0] == "OSError" and lines[-1] == "0", r.stdout  # the error surfaced, the file is as before
    all_lines_parse(log)


# ------------------------------------------------------------------ one lock with stock Optuna


def blocked_on(monkeypatch, cls, thread_name: str) -> threading.Event:
    """An event set when the thread `thread_name` tries to take `<log>.lock` and finds it held: evidence that a
    writer reached the lock and is waiting, not merely that it has not got there yet. cls: the owner of the
    `os.symlink` call that takes the lock (the tool's SymlinkLock._create; stock Optuna calls os.symlink itself)."""
    blocked = threading.Event()
    real = os.symlink

    def symlink(*a, **kw):
        try:
            return real(*a, **kw)
        except FileExistsError:
            if threading.current_thread().name == thread_name:
                blocked.set()
            raise

    monkeypatch.setattr(os, "symlink", symlink)
    assert cls is None or "os.symlink" in inspect.getsource(cls)  # the lock is taken through os.symlink
    return blocked


def test_tool_writer_waits_for_a_stock_optuna_lock(tmp_path, monkeypatch):
    log = tmp_path / "j.log"
    study = fill(f"journal:{log}", "a", 1)
    lock = JournalFileSymlinkLock(str(log))  # what every stock writer takes
    lock.acquire()
    size = log.stat().st_size
    blocked = blocked_on(monkeypatch, ts.SymlinkLock, "tool-writer")
    th = threading.Thread(target=study.set_user_attr, args=("k", 1), name="tool-writer")
    try:
        th.start()
        assert blocked.wait(60), "the tool's writer never reached the lock"
        assert th.is_alive() and log.stat().st_size == size, "the tool appended while a stock writer held <log>.lock"
    finally:
        lock.release()
        th.join(60)
    assert not th.is_alive() and log.stat().st_size > size
    assert optuna.load_study(study_name="a", storage=stock(log)).user_attrs["k"] == 1


def test_stock_optuna_writer_waits_for_the_tool(tmp_path, monkeypatch):
    log = tmp_path / "j.log"
    fill(f"journal:{log}", "a", 1)
    backend = JournalFileBackend(str(log))
    size = log.stat().st_size
    th = threading.Thread(target=backend.append_logs, args=([{"op_code": 0, "worker_id": "w", "study_name": "s",
                                                               "directions": [1]}],), name="stock-writer")
    with ts.journal_lock(log):
        blocked = blocked_on(monkeypatch, JournalFileSymlinkLock, "stock-writer")
        th.start()
        assert blocked.wait(60), "the stock writer never reached the lock"
        assert th.is_alive() and log.stat().st_size == size, "a stock writer appended while the tool held its lock"
    th.join(60)
    assert not th.is_alive() and "s" in optuna.get_all_study_names(stock(log))


@posix_only
@pytest.mark.filterwarnings("ignore:The value of `grace_period` might be too small")
def test_a_dead_writers_lock_is_taken_over_after_the_grace_period(tmp_path, monkeypatch, capfd):
    """A stock client given `runs/j.log` (the `optuna` CLI, optuna-dashboard) and killed while it held
    the lock leaves `runs/j.log.lock -> runs/j.log`, a dangling link: Optuna's own waiter then spins
    for ever. The tool's writers take it over after the grace period."""
    (tmp_path / "runs").mkdir()
    monkeypatch.chdir(tmp_path)
    fill("journal:runs/j.log", "a", 1)
    os.symlink("runs/j.log", "runs/j.log.lock")  # what JournalFileSymlinkLock("runs/j.log") creates
    t0 = time.monotonic()
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with ts.JournalLock("runs/j.log", grace_period=1):
            waited = time.monotonic() - t0
            assert os.path.islink("runs/j.log.lock")  # ours now
    assert waited >= 1 and not os.path.lexists("runs/j.log.lock")  # not before the grace period (no upper bound)
    assert any("taking it over" in m for m in run_warnings(seen))


def test_importable_and_locked_without_fcntl(tmp_path, cli_env):
    """Windows has no fcntl: the module imports, and Optuna's own lock alone guards the appends."""
    code = textwrap.dedent("""
        import os, sys, threading, time
        import optuna
        from optuna.storages.journal import JournalFileSymlinkLock
        sys.modules["fcntl"] = None  # `import fcntl` now raises ImportError, as on Windows
        import tuning.storage as ts
        assert ts.fcntl is None
        path = sys.argv[1]
        study = optuna.create_study(study_name="w", storage=ts.open_storage("journal:" + path))
        study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=3)
        assert not os.path.exists(path + ".flock")
        lock = JournalFileSymlinkLock(path)
        lock.acquire()
        size = os.path.getsize(path)
        blocked, real = threading.Event(), os.symlink
        def symlink(*a, **kw):  # the writer reached the lock and found it held
            try:
                return real(*a, **kw)
            except FileExistsError:
                blocked.set()
                raise
        os.symlink = symlink
        th = threading.Thread(target=study.set_user_attr, args=("k", 1))
        th.start()
        reached = blocked.wait(60)
        waited = th.is_alive() and os.path.getsize(path) == size
        lock.release()
        th.join(60)
        print(reached, waited, len(study.trials), study.user_attrs)
    """)
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "j.log")], capture_output=True, text=True,
                       env=cli_env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "True", "3", "{'k':", "1}"], r.stdout


# ------------------------------------------------------------------ the stress test


class QuickObjective:
    """Stands in for tuning.objective.Objective in the tool's workers: two parameters, no simulation.
    The worker that gets trial `tear_at` plays a writer dying mid-record, at a moment the events fix: once the
    other tool worker has run a trial and the stock writer has run its first half and paused, it appends a
    fragment under Optuna's lock, writes (the tool's repair cuts the fragment), lets the stock writer go on, and
    waits for one more stock trial. So the records interleave tool -> stock -> tool -> stock -> tool whatever the
    scheduling."""

    def __init__(self, path: str, tear_at: int, paused, torn, stock_done) -> None:
        self.path, self.tear_at, self.paused, self.torn, self.stock_done = path, tear_at, paused, torn, stock_done

    def baseline(self):
        return {}

    def prepare(self):
        pass

    def __call__(self, trial, multi_objective=False, guard=None):
        x, y = trial.suggest_float("x", 0, 1), trial.suggest_float("y", 0, 1)
        if trial.number == self.tear_at:
            me = trial.user_attrs["pid"]
            wait_for(lambda: any(t.user_attrs.get("pid") not in (None, me)
                                 for t in trial.study.get_trials(deepcopy=False)), "the other tool worker")
            if not self.paused.wait(60):  # the stock writer ran its first half and waits
                raise RuntimeError("the stock writer did not pause")
            lock = JournalFileSymlinkLock(self.path)
            lock.acquire()
            try:
                with open(self.path, "ab") as f:
                    f.write(FRAGMENT)
            finally:
                lock.release()
            trial.set_user_attr("after_tear", True)  # the tool's next append: it must cut the fragment
            n = self.stock_done.value
            self.torn.set()
            wait_for(lambda: self.stock_done.value > n, "a stock trial after the tear")
        with guard or contextlib.nullcontext():
            time.sleep(0.005)
        return x + y


def wait_for(fn, what: str, limit: float = 60.0) -> None:
    """Poll a state, with a generous limit (not a speed bound)."""
    deadline = time.monotonic() + limit
    while not fn():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _stock_writer(path: str, n: int, started, paused, torn, stock_done) -> None:
    """A plain Optuna process: its own trials in its own study on the same file, once the tool's workers run;
    after its first half it pauses until the tear has happened."""
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = optuna.load_study(study_name="stock", storage=stock(path), sampler=optuna.samplers.RandomSampler(1))
    started.wait(60)

    def objective(t):
        t.set_user_attr("pid", os.getpid())
        time.sleep(0.005)
        return t.suggest_float("z", 0, 1)

    for i in range(n):
        if i == n // 2:
            paused.set()
            torn.wait(60)
        study.optimize(objective, n_trials=1)
        with stock_done.get_lock():
            stock_done.value += 1


class Started(QuickObjective):
    """Sets `started` once the tool's first trial exists (the stock writer starts after it)."""

    def __init__(self, *a, started) -> None:
        super().__init__(*a)
        self.started = started

    def __call__(self, trial, multi_objective=False, guard=None):
        self.started.set()
        return super().__call__(trial, multi_objective, guard)


@posix_only
def test_stress_two_tool_workers_one_stock_writer_and_a_torn_tail(tmp_path, capfd):
    """2 tool workers (tuning.workers.run_parallel) and 1 stock-Optuna writer append to one file
    at once; midway a writer dies mid-record (a fragment under the lock, no newline). Every record
    parses with stock Optuna, the counts are exact, and the fragment is all that was dropped."""
    from tuning.study import GracefulStop
    from tuning.workers import RunSpec, run_parallel

    n_tool, n_stock = 60, 30
    log = tmp_path / "j.log"
    url = f"journal:{log}"
    for name in ("tool", "stock"):
        optuna.create_study(study_name=name, storage=ts.open_storage(url))
    # spawn-made events work in forked and in spawned children (run_parallel picks its start method)
    ctx = mp.get_context("spawn")
    started, paused, torn = (ctx.Event() for _ in range(3))
    stock_done = ctx.Value("i", 0)
    obj = Started(str(log), n_tool // 2, paused, torn, stock_done, started=started)
    spec = RunSpec(url, "tool", obj, "random", 0, 0, False, run_id="stress", heartbeat=0.5, grace=60.0, n_params=2)
    writer = mp.get_context("fork").Process(target=_stock_writer,
                                            args=(str(log), n_stock, started, paused, torn, stock_done))
    tornfile = tmp_path / "j.log.torn"

    writer.start()
    try:
        run_parallel(spec, n_tool, 2, None, GracefulStop(), lambda n: None)
    finally:
        started.set()
        torn.set()
        writer.join(60)
        if writer.is_alive():
            writer.kill()
    assert writer.exitcode == 0

    recs = all_lines_parse(log)
    stock_ids = {r["worker_id"] for r in recs if r["op_code"] == 4 and r["study_id"] == 1}  # its CREATE_TRIALs
    side = [r["worker_id"] in stock_ids for r in recs]
    assert sum(a != b for a, b in zip(side, side[1:])) >= 4  # tool, stock, tool, stock, tool at least
    tool, other = stock_trials(log, "tool"), stock_trials(log, "stock")
    assert [t.number for t in tool] == list(range(n_tool))
    assert [t.number for t in other] == list(range(n_stock))
    assert all(t.state == TrialState.COMPLETE for t in tool + other)
    assert [t.number for t in tool if t.user_attrs.get("after_tear")] == [n_tool // 2]
    assert len({t.user_attrs["pid"] for t in tool}) == 2  # both workers did work
    # the stock writer ran alongside the workers, not before or after them
    assert min(t.datetime_start for t in other) < max(t.datetime_complete for t in tool)
    assert min(t.datetime_start for t in tool) < max(t.datetime_complete for t in other)
    assert tornfile.read_bytes() == FRAGMENT + b"\n"
    assert not os.path.lexists(f"{log}.lock")
    assert capfd.readouterr().err.count("torn last record") == 1


# ------------------------------------------------------------------ recovery


def _broken_journal(tmp_path) -> tuple[Path, bytes]:
    """A journal as an append onto a torn record left it (a fragment with the next record glued on,
    more records after it), plus a line of rubbish and a torn tail; and the healthy file it came from."""
    healthy = tmp_path / "healthy.log"
    fill(f"journal:{healthy}", "a", 4)
    fill(f"journal:{healthy}", "b", 3, seed=1)
    data = healthy.read_bytes()
    lines = data.split(b"\n")[:-1]
    k = len(lines) // 2
    broken = b"".join(x + b"\n" for x in lines[:k]) + FRAGMENT
    broken += b"".join(x + b"\n" for x in lines[k:k + 3]) + b"rubbish\n"
    broken += b"".join(x + b"\n" for x in lines[k + 3:]) + FRAGMENT[:20]
    log = tmp_path / "j.log"
    log.write_bytes(broken)
    with pytest.raises(ValueError):  # no stock client reads it any more
        stock(log)
    return log, data


def test_recover_keeps_every_record_and_moves_the_rest_aside(tmp_path, cli_env):
    log, healthy = _broken_journal(tmp_path)
    original = log.read_bytes()
    r = subprocess.run([sys.executable, "-m", "tuning.recover", str(log)], capture_output=True, text=True,
                       env=cli_env, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    n = healthy.count(b"\n")
    assert f"kept {n} records" in r.stdout and "dropped 3 damaged" in r.stdout, r.stdout
    assert "2 studies, 7 trials survive" in r.stdout, r.stdout
    assert log.read_bytes() == healthy  # the glued record cut out of its line, nothing else changed
    assert (tmp_path / "j.log.bak").read_bytes() == original
    assert (tmp_path / "j.log.torn").read_bytes() == FRAGMENT + b"\n" + b"rubbish\n" + FRAGMENT[:20] + b"\n"
    assert len(stock_trials(log, "a")) == 4 and len(stock_trials(log, "b")) == 3
    assert not list(tmp_path.glob("*.recover"))  # no temporary file left

    again = subprocess.run([sys.executable, "-m", "tuning.recover", f"journal:{log}"], capture_output=True,
                           text=True, env=cli_env, cwd=tmp_path, timeout=60)
    assert again.returncode == 0 and "nothing to recover" in again.stdout, again.stdout + again.stderr
    assert not (tmp_path / "j.log.bak.2").exists()


def test_recover_refuses_a_missing_file(tmp_path, cli_env):
    r = subprocess.run([sys.executable, "-m", "tuning.recover", "runs/nope.log"], capture_output=True, text=True,
                       env=cli_env, cwd=tmp_path, timeout=60)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "nope.log" in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ reading commands, users' clients


def test_open_storage_create_false_creates_nothing(tmp_path):
    for url in (f"journal:{tmp_path}/runs/nope.log", f"{tmp_path}/nope.log", f"sqlite:///{tmp_path}/runs/nope.db"):
        with pytest.raises(ts.StorageError, match="does not exist"):
            ts.open_storage(url, create=False)
    assert list(tmp_path.iterdir()) == []
    log = tmp_path / "j.log"
    fill(f"journal:{log}", "a", 2)
    with open(log, "ab") as f:
        f.write(FRAGMENT)
    before = sorted(p.name for p in tmp_path.iterdir())
    data = log.read_bytes()
    assert ts.study_names(ts.open_storage(f"journal:{log}", create=False)) == ["a"]
    assert log.read_bytes() == data and sorted(p.name for p in tmp_path.iterdir()) == before  # nothing changed


def test_client_commands_work_in_optunas_own_clients(tmp_path, cli_env):
    from optuna_dashboard._storage_url import get_storage

    (tmp_path / "runs").mkdir()
    url = f"journal:{tmp_path}/runs/j.log"
    fill(url, "my study", 3)
    with contextlib.chdir(tmp_path):  # the tool was given a relative path
        dash, cli = ts.client_commands("journal:runs/j.log", "my study")
    log = tmp_path / "runs" / "j.log"
    assert dash == f"optuna-dashboard {shlex.quote(str(log))}"
    assert cli == (f"optuna trials --storage {shlex.quote(str(log))} --storage-class JournalFileBackend "
                   "--study-name 'my study'")
    elsewhere = tmp_path / "elsewhere"  # the printed commands work from any folder
    elsewhere.mkdir()
    r = subprocess.run(shlex.split(cli), capture_output=True, text=True, env=cli_env, cwd=elsewhere, timeout=60)
    assert r.returncode == 0, r.stderr
    assert sum(" COMPLETE " in line for line in r.stdout.splitlines()) == 3, r.stdout
    with contextlib.chdir(elsewhere):
        assert optuna.get_all_study_names(get_storage(shlex.split(dash)[1])) == ["my study"]

    db = f"sqlite:///{tmp_path}/t.db"
    fill(db, "s", 2)
    assert ts.client_commands(db, "s") == [f"optuna-dashboard {db}", f"optuna trials --storage {db} --study-name s"]
    with contextlib.chdir(tmp_path):
        assert ts.client_commands("sqlite:///t.db", "s")[0] == f"optuna-dashboard {db}"
    assert ts.client_commands("postgresql://u@h/d", "s")[0] == "optuna-dashboard postgresql://u@h/d"


@posix_only
def test_a_lock_left_by_a_killed_writer_of_the_tool_is_taken_over_at_once(tmp_path):
    """A writer of the tool SIGKILLed while it holds the journal's lock leaves `<log>.lock` behind (its flock goes
    with it). The next writer of the tool knows that lock file for its dead maker's (the record in `<log>.flock`)
    and takes it over at once, with no grace period: with grace_period=None it would otherwise wait for ever."""
    log = tmp_path / "j.log"
    fill(f"journal:{log}", "a", 1)
    code = ("import os, signal, sys; import tuning.storage as ts; "
            f"lock = ts.JournalLock({str(log)!r}); lock.acquire(); print('held', flush=True); "
            "os.kill(os.getpid(), signal.SIGKILL)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "held" and r.returncode == -signal.SIGKILL
    assert os.path.islink(str(log) + ".lock")  # left behind
    got = threading.Event()

    def take() -> None:
        with ts.JournalLock(log, grace_period=None):
            got.set()

    with warnings.catch_warnings(record=True) as seen:  # recorded here, not in the thread (module-wide state)
        warnings.simplefilter("always")
        t = threading.Thread(target=take, daemon=True)
        t.start()
        t.join(120)  # a hang guard, not a speed bound: without the record this waits for ever
    assert got.is_set(), "the dead writer's lock was not taken over"
    assert any("died holding it" in m for m in run_warnings(seen))
    assert not os.path.lexists(str(log) + ".lock")
