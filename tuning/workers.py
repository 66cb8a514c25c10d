"""Running trials: in this process or in N worker processes on one study, crash-safe.

- Exact totals: every worker claims a trial slot from one shared counter before it
  asks Optuna for a trial, so `--trials N` is exact over all workers (Optuna's
  MaxTrialsCallback would overshoot by up to N - 1).
- Liveness: every trial records host, pid and this command's run id (a new trial is born
  with them, in one storage write: `_ask`). On every shared
  storage (journal, PostgreSQL, SQLite) a thread here writes a `heartbeat` time into
  the trial's user attributes, and every worker, before each trial, marks FAIL the
  RUNNING trials whose heartbeat is older than the grace period. Trials run through
  Optuna's ask and tell (no logging, no warnings filters), so Optuna's own RDB
  heartbeat, which lives in its optimize loop, is not used.
- A dead process is not waited for: a RUNNING trial whose `host` is this host and
  whose `pid` is gone (or a zombie, or a new process under a reused pid: its start
  time, recorded in the trial's `proc` attribute, differs) is marked FAIL at once,
  not after the grace period (`process_gone`). Trials of the reaping run itself keep
  the two paths above (heartbeat, then the run's exit).
- A worker dies with its command: on Linux the kernel kills it when the command
  dies (prctl PR_SET_PDEATHSIG, SIGKILL: as a kill of the whole process group
  would); elsewhere it stops before its next trial once its parent is gone. Its
  running trial is left RUNNING, for the next run's reaper (dead pid: at once).
- A worker that fails (a full disk, a storage error, a bug) prints nothing: its
  error goes to the command, which raises it once all workers have stopped (one
  line, as every error of the command).
- The final step of the command marks FAIL this run's trials still RUNNING (its
  workers are all gone by then) and runs any slots a dead worker never used.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import pickle
import signal
import socket
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import optuna
from optuna.storages import BaseStorage, RDBStorage
from optuna.trial import TrialState

from model.dae import JitWarning
from model.errors import RunError, RunWarning, one_line_warning
from model.interrupt import caused_by_interrupt, interruptible, waiting_threads

from .objective import Objective, TrialFailed
from .space import distributions
from .storage import hide_password, open_storage
from .study import GracefulStop, derived_seed, make_sampler


def start_method() -> str:
    """fork on Linux when no other thread runs (the workers start in milliseconds with the parent's
    modules and compiled integrators copied, not shared; the parent calls no integrator while they
    run); spawn elsewhere (macOS, where fork is unsafe, and Windows), and whenever a thread is alive,
    since a forked child inherits any lock a thread held. `Objective` pickles without its loops."""
    # a thread only waiting for this one (tune's caller: tuning.job.run_stoppable) holds no lock
    if sys.platform.startswith("linux") and threading.active_count() - waiting_threads() == 1:
        return "fork"
    return "spawn"


@dataclass
class RunSpec:
    """Everything a worker needs; picklable (the objective drops its integrators)."""

    storage_url: str | None  # None: an in-memory study (one process)
    study_name: str
    objective: Objective
    sampler: str
    seed: int | None
    n_existing: int
    multi_objective: bool
    run_id: str
    heartbeat: float = 2.0  # s, between heartbeats (the run sets it; tuning.job.RUN holds the default)
    grace: float = 10.0  # s, without a heartbeat before a RUNNING trial counts as dead
    n_params: int = 12


def open_study(spec: RunSpec, worker: int = 0, storage: BaseStorage | None = None) -> tuple[optuna.Study, BaseStorage]:
    """The study with this worker's sampler, and the storage it was opened on (the reaper writes to other
    processes' trials through the storage's public API); `storage`: one already open (an in-memory one)."""
    if storage is None:
        storage = open_storage(spec.storage_url)
    sampler = make_sampler(spec.sampler, derived_seed(spec.seed, spec.n_existing, worker), spec.multi_objective,
                           spec.n_params)
    return optuna.load_study(study_name=spec.study_name, storage=storage, sampler=sampler), storage


EXITED_PREFIX = "its worker exited"  # the reasons of a trial whose worker is known to be gone
EXITED = f"{EXITED_PREFIX} before finishing it"
HEARTBEAT_PREFIX = "no heartbeat"
_PR_SET_PDEATHSIG = 1  # prctl(2)


def process_identity() -> str | None:
    """What tells this process from a later one under the same pid: `<boot id>/<pid namespace>/<start time>`
    (Linux: /proc; the start in clock ticks since boot). None where /proc does not say: then only the pid is
    compared, and a pid reused since the worker died is taken for it alive (its trial waits for the grace
    period, as before)."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
        return f"{boot}/{os.readlink('/proc/self/ns/pid')}/{_stat(os.getpid())[19]}"
    except (OSError, IndexError):
        return None


def _stat(pid: int) -> list[str]:
    """Fields of /proc/<pid>/stat from the state on (the name, in parentheses, may hold spaces)."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def process_gone(pid, identity: str | None = None) -> bool:
    """Whether process `pid` of this host is certainly gone: no such process, a zombie, or another process
    under the same pid (its start time differs from the one in `identity`, what `process_identity` gave the
    worker). False when unsure: an identity from another boot or pid namespace (another machine or container
    under the same host name, or a reboot: left to the heartbeat), a process of another user, no pid. Without an
    identity (an earlier version's trial, or no /proc) only the pid is looked up."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    if identity is not None:
        mine = process_identity()
        if mine is None or identity.count("/") < 2 or identity.rsplit("/", 1)[0] != mine.rsplit("/", 1)[0]:
            return False  # not provably this kernel and pid namespace: its pids are not ours to look up
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # PermissionError: alive, another user's
        return False
    try:
        fields = _stat(pid)
    except (OSError, IndexError):
        return False  # no /proc (not Linux): it answered the signal, so it lives
    if fields[0] in ("Z", "X"):  # a zombie: dead, its parent has not collected it yet
        return True
    return identity is not None and fields[19] != identity.rsplit("/", 1)[1]  # the pid was reused


def _fail(storage: BaseStorage, study_id: int, t: optuna.trial.FrozenTrial, reason: str) -> bool:
    """Mark another process's trial FAIL with its reason (Optuna's Study has no public call for a trial
    it did not start, its storage has)."""
    try:
        trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, t.number)
        storage.set_trial_user_attr(trial_id, "fail_reason", reason)
        return storage.set_trial_state_values(trial_id, state=TrialState.FAIL)
    except Exception:  # it finished meanwhile
        return False


LABEL_WAIT = 5.0  # s: a RUNNING trial without its process's labels after this long was taken by one that died


def reap_stale(study: optuna.Study, storage: BaseStorage, grace: float, run_id: str | None = None, *,
               live_run: str | None = None) -> int:
    """Mark FAIL the RUNNING trials whose worker is dead.

    Parameters
    ----------
    study : optuna.Study
        The study.
    storage : BaseStorage
        The storage the study was opened on (not the wrapper Optuna keeps inside the study).
    grace : float
        s without a heartbeat before a trial counts as dead. A trial without the `heartbeat` attribute is judged
        by its start, except an RDB trial without this tool's `run_id`: an earlier version's, which beat through
        Optuna's own heartbeat table and is left to it.
    run_id : str, optional
        A run whose workers have all exited: every RUNNING trial of that run is marked FAIL.
    live_run : str, optional
        The run the caller belongs to, whose trials are judged by their heartbeat only (the run reaps them
        itself when its workers have exited). Any other trial of a process of this host that is gone
        (`process_gone`) is marked FAIL at once, without waiting for `grace`.

    Returns
    -------
    int
        How many trials were marked FAIL.
    """
    rdb = isinstance(storage, RDBStorage)
    study_id = storage.get_study_id_from_name(study.study_name)
    n = 0
    now = time.time()
    host = socket.gethostname()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        ua = t.user_attrs
        if run_id is not None and ua.get("run_id") == run_id:
            n += _fail(storage, study_id, t, EXITED)
            continue
        if (live_run is None or ua.get("run_id") != live_run) and ua.get("host") == host \
                and process_gone(ua.get("pid"), ua.get("proc")):  # no need to wait for its heartbeat to age
            n += _fail(storage, study_id, t, f"{EXITED_PREFIX}: process {ua.get('pid')} on {host} is gone")
            continue
        beat = ua.get("heartbeat")
        if beat is None:  # not beaten yet (just asked), or on an RDB storage an earlier version's trial
            start = t.datetime_start.timestamp() if t.datetime_start else now
            # a trial taken but never labelled with its process (its taker died between the two writes: the
            # enqueued baseline, which `ask` takes): no one can beat for it; its labels follow within milliseconds
            wait = grace if "pid" in ua else min(grace, LABEL_WAIT)
            stale = now - start > wait and (not rdb or "run_id" in ua)
        else:
            stale = now - float(beat) > grace
        if stale:
            n += _fail(storage, study_id, t,
                       f"{HEARTBEAT_PREFIX} for {grace:g} s from {ua.get('host')}:{ua.get('pid')}")
    return n


def unlabelled(study: optuna.Study, storage: BaseStorage) -> set[int]:
    """The RUNNING trials that do not say which process runs them (no `pid`): taken by a process that died before
    its labels, which follow the take within milliseconds, one write each (a kill between the `run_id` and the
    `pid` leaves the first alone: the soak's baseline round). None on an RDB storage, where a trial of an earlier
    version of the tool has no labels either and beats through Optuna's own heartbeat table (left to reap_stale,
    as there)."""
    rdb = isinstance(storage, RDBStorage)
    return {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
            if "pid" not in t.user_attrs and not rdb}


def reap_unlabelled(study: optuna.Study, storage: BaseStorage, seen: set[int]) -> int:
    """Mark FAIL the trials of `seen` (`unlabelled` at the start of a run) that are still unlabelled at its end,
    seconds later: their taker is gone (reap_stale waits LABEL_WAIT for them, which a short run may not last)."""
    if not seen:
        return 0
    study_id = storage.get_study_id_from_name(study.study_name)
    still = seen & unlabelled(study, storage)
    return sum(_fail(storage, study_id, t, f"{EXITED_PREFIX}: taken, but never labelled by its process")
               for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)) if t.number in still)


class Heartbeat:
    """Writes time.time() into the trial's `heartbeat` user attribute every `interval` s."""

    def __init__(self, trial: optuna.Trial, interval: float, url: str | None = None) -> None:
        self.trial, self.interval, self.url = trial, interval, url  # url: to keep its password out of a warning
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        failed = 0
        while not self._stop.wait(self.interval):
            try:
                self.trial.set_user_attr("heartbeat", time.time())
                failed = 0
            except Exception as exc:  # a storage hiccup: say so, keep beating
                failed += 1
                if failed == 1:
                    why = hide_password(str(exc), self.url) if self.url else str(exc)
                    warnings.warn(f"heartbeat of trial {self.trial.number} failed ({exc.__class__.__name__}: "
                                  f"{why}); retrying", RunWarning, stacklevel=1)

    def __enter__(self) -> Heartbeat:
        self.trial.set_user_attr("heartbeat", time.time())
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def run_trials(study: optuna.Study, storage: BaseStorage, spec: RunSpec, claim: Callable[[], bool],
               stop: GracefulStop, on_done: Callable[[], None] = lambda: None,
               callbacks: tuple[Callable, ...] = ()) -> bool:
    """Claim a slot, run one trial, repeat. Returns True when interrupted.

    Each trial goes through Optuna's ask and tell (no logging of its own, no warnings filters: a library call
    prints nothing); a thread writes its heartbeat into the trial while it runs, on every shared storage (the
    reaper reads it on the journal and on RDB storages alike). callbacks: called as callback(study, trial)
    after each trial, as Optuna's optimize would."""
    obj = spec.objective
    beats = spec.storage_url is not None  # an in-memory study has no other process to tell that it lives
    attrs = trial_labels(spec)
    dists = distributions(obj.controller) if isinstance(obj, Objective) else None  # for a sampler that draws

    def one_trial() -> None:
        trial = take_trial(study, storage, attrs, dists, beats)
        number = trial.number
        try:
            with Heartbeat(trial, spec.heartbeat, spec.storage_url) if beats else contextlib.nullcontext():
                values = obj(trial, spec.multi_objective, guard=stop.simulating())
        except TrialFailed:  # its reason is in its user attributes
            if stop.aborted:  # the abort landed in the run: it is the reason, not the failure it caused
                _set_reason(trial, stop.trial_reason())
            _tell(study, trial, number, spec, state=TrialState.FAIL)
            if stop.aborted:
                raise KeyboardInterrupt from None
        except BaseException as exc:  # an abort (KeyboardInterrupt) or a bug: the trial fails, the error goes on
            interrupt = caused_by_interrupt(exc)
            if interrupt:
                _set_reason(trial, stop.trial_reason())
            if _tell(study, trial, number, spec, state=TrialState.FAIL) is None and not interrupt \
                    and isinstance(exc, Exception) and was_reaped(study, number):
                return  # it came from writing to the trial another worker had reaped meanwhile: said, go on
            if interrupt and not isinstance(exc, KeyboardInterrupt):
                raise KeyboardInterrupt from exc
            raise
        else:
            after_tell(study, _tell(study, trial, number, spec, values=values), callbacks, stop)

    try:
        while not stop.requested:
            if beats:
                reap_stale(study, storage, spec.grace, live_run=spec.run_id)
            if not claim():
                break
            one_trial()
            on_done()
    except KeyboardInterrupt:
        if stop.aborted:  # the stop's own abort: the run ends here, as asked
            return True
        raise  # an interrupt without a request (a kernel's, Python's own SIGINT handler): the caller's
    return stop.requested


def _set_reason(trial: optuna.Trial, reason: str) -> None:
    with contextlib.suppress(Exception):  # reaped meanwhile: its tell says so
        trial.set_user_attr("fail_reason", reason)


def trial_labels(spec: RunSpec) -> dict:
    """Who runs a trial: the run id, host and pid, and on a shared storage the process identity that tells a
    reused pid from this process (reap_stale)."""
    ident = (("proc", process_identity()),) if spec.storage_url is not None else ()
    return {k: v for k, v in (("run_id", spec.run_id), ("host", socket.gethostname()), ("pid", os.getpid()), *ident)
            if v is not None}


def take_trial(study: optuna.Study, storage: BaseStorage, attrs: dict, distributions: dict | None, beats: bool,
               params: dict | None = None) -> optuna.Trial:
    """The next trial, labelled with `attrs`: born with them (and its gains) in one write on a shared storage
    (`_ask`), as Optuna's ask makes it in memory (`params`, drawn already: created with them there too). Taken
    whole: a Ctrl-C meanwhile is raised once it carries its labels (the run's interrupt fails it by its run id)."""
    return interruptible(_take_trial, study, storage, attrs, distributions, beats, params)


def _take_trial(study: optuna.Study, storage: BaseStorage, attrs: dict, distributions: dict | None, beats: bool,
                params: dict | None = None) -> optuna.Trial:
    if beats or params is not None:
        trial = _ask(study, storage, attrs if beats else {}, distributions, params)
    else:
        trial = study.ask()
    for k, v in attrs.items():
        if trial.user_attrs.get(k) != v:
            trial.set_user_attr(k, v)
    return trial


def after_tell(study: optuna.Study, frozen: optuna.trial.FrozenTrial | None, callbacks: tuple[Callable, ...],
               stop: GracefulStop) -> None:
    """The callbacks, as Optuna's optimize calls them after a trial (None: the trial was reaped meanwhile, no
    callback); a callback's study.stop() requests the graceful stop, once (a second request would abort)."""
    if not callbacks or frozen is None:
        return
    with _as_in_optimize(study):
        for cb in callbacks:
            cb(study, frozen)
    if _stop_flag(study) and not stop.requested:
        stop.request()


def _ask(study: optuna.Study, storage: BaseStorage, attrs: dict, distributions: dict | None = None,
         params: dict | None = None) -> optuna.Trial:
    """study.ask(), but a new trial is born RUNNING with `attrs` (who runs it) in one storage write, so that a
    worker killed at any moment leaves no RUNNING trial that does not say whose it is (ask writes the trial,
    then each attribute). With a sampler that draws without a trial (`draw`, the per-joint sampler) and the
    trial's `distributions`, its parameters are in that write too (ask writes each one: a transaction each on
    an RDB storage); `params`: drawn already (the batches drawn ahead, tuning/batch.py). An enqueued trial (the
    baseline) is taken as Optuna's ask takes it (WAITING -> RUNNING, one write that only one process wins): its
    attributes follow."""
    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    if waiting:  # taken as Optuna's ask takes it, but never a new trial instead (ask creates one, unlabelled,
        # when another process took the waiting trial first: a kill before its labels left it RUNNING unowned)
        study_id = storage.get_study_id_from_name(study.study_name)
        for t in waiting:
            trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, t.number)
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):  # finished meanwhile
                if storage.set_trial_state_values(trial_id, state=TrialState.RUNNING):  # False: taken
                    return optuna.Trial(study, trial_id)
    draw = getattr(study.sampler, "draw", None)
    if params is None:
        params = draw(study, distributions) if draw is not None and distributions else {}
    study.add_trial(optuna.trial.create_trial(state=TrialState.RUNNING, user_attrs=attrs, params=params,
                                              distributions={n: distributions[n] for n in params}))
    mine = [t for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
            if all(t.user_attrs.get(k) == v for k, v in attrs.items())]
    number = max(t.number for t in mine)
    trial_id = storage.get_trial_id_from_study_id_trial_number(storage.get_study_id_from_name(study.study_name),
                                                               number)
    return optuna.Trial(study, trial_id)  # as ask builds it


@contextlib.contextmanager
def _as_in_optimize(study: optuna.Study):
    """Callbacks run as under Optuna's optimize, where `study.stop()` is allowed (outside, Optuna refuses it).
    Optuna keeps that state in private attributes; without them the callbacks just run."""
    local = getattr(study, "_thread_local", None)
    if local is None or not hasattr(study, "_stop_flag"):
        yield
        return
    before = getattr(local, "in_optimize_loop", False)
    local.in_optimize_loop = True
    try:
        yield
    finally:
        local.in_optimize_loop = before


def _stop_flag(study: optuna.Study) -> bool:
    """study.stop() was called (and is now taken: the flag is cleared)."""
    if getattr(study, "_stop_flag", False):
        study._stop_flag = False
        return True
    return False


def _tell(study: optuna.Study, trial: optuna.Trial, number: int, spec: RunSpec, **kw):
    """Tell the trial's end and return its FrozenTrial. If another worker reaped it meanwhile (Optuna refuses the
    tell), say so and return None: the caller goes on."""
    try:
        return study.tell(trial, **kw)
    except (ValueError, RuntimeError):
        if not was_reaped(study, number):
            raise
        warnings.warn(f"trial {number} (pid {os.getpid()}) was marked FAIL by another worker while it ran (no "
                      f"heartbeat for {spec.grace:g} s: a stopped or suspended process?); going on", RunWarning,
                      stacklevel=2)
        return None


def was_reaped(study: optuna.Study, number: int | None) -> bool:
    """Whether trial `number` is FAIL in the storage (another worker reaped it; Optuna then refuses its tell)."""
    if number is None:
        return False
    t = next((t for t in study.get_trials(deepcopy=False) if t.number == number), None)
    reason = (t.user_attrs.get("fail_reason") or "") if t is not None else ""
    # only the reaper's reasons: a FAIL that Optuna set for an error of the objective is not a reaped trial
    return t is not None and t.state == TrialState.FAIL and reason.startswith((HEARTBEAT_PREFIX, EXITED_PREFIX))


def _die_with_parent(parent: int) -> None:
    """Linux: have the kernel SIGKILL this worker when its parent dies (prctl PR_SET_PDEATHSIG), as a kill of the
    whole process group would, mid-write or not: the journal's torn-tail repair and the reaper are made for
    that. A parent already gone before the call: exit now."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:
        os._exit(1)


def _portable(exc: BaseException, url: str | None = None) -> bytes:
    """A worker's error as the command can raise it again: the exception itself when it survives pickling
    (an OSError keeps its errno and file) and its message holds no password of `url`, else a RunError with its
    type and (cleaned) message."""
    text = str(exc)
    clean = hide_password(text, url) if url else text
    if clean == text:
        with contextlib.suppress(Exception):
            blob = pickle.dumps(exc)
            if type(pickle.loads(blob)) is type(exc):
                return blob
    return pickle.dumps(RunError(f"{exc.__class__.__name__}: {clean}"))


def _worker(spec: RunSpec, index: int, counter, limit: int, deadline: float, halt, done, errors,
            parent: int) -> None:
    _die_with_parent(parent)
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    warnings.showwarning = one_line_warning  # a child process: its warnings are lines on stderr, as the command's
    for category in (RunWarning, JitWarning):
        warnings.simplefilter("always", category)
    stop = GracefulStop(restore=False, quiet=True)
    try:
        with stop:
            study, storage = open_study(spec, index)
            obj = spec.objective  # arrives with the parent's baseline limits, without integrators
            obj.baseline()
            obj.prepare()  # each process builds (or loads from the JIT cache) its own integrators

            def claim() -> bool:
                if halt.is_set() or time.time() > deadline:
                    return False
                if os.getppid() != parent:  # the command died (where no PDEATHSIG killed us): no new trial
                    stop.request()
                    return False
                with counter.get_lock():
                    if counter.value >= limit:
                        return False
                    counter.value += 1
                    return True

            def on_done() -> None:
                with done.get_lock():
                    done.value += 1

            run_trials(study, storage, spec, claim, stop, on_done)
    except Exception as exc:  # said once, by the command (a traceback per worker would bury it)
        errors.put(_portable(exc, spec.storage_url))
        sys.exit(1)


def run_parallel(spec: RunSpec, n_trials: int, workers: int, timeout: float | None, stop: GracefulStop,
                 progress: Callable[[int], None]) -> bool:
    """N worker processes on the study; returns True when interrupted.

    Raises
    ------
    Exception
        The first error a worker stopped on (a full disk, a storage that failed, a bug), once every worker has
        stopped: the others are halted after their running trial. A worker killed by a signal raises nothing:
        the command reaps its trial and runs its slots.
    """
    ctx = mp.get_context(start_method())
    counter, done = ctx.Value("i", 0), ctx.Value("i", 0)
    halt = ctx.Event()
    errors = ctx.SimpleQueue()
    deadline = time.time() + timeout if timeout else float("inf")
    procs = [ctx.Process(target=_worker, args=(spec, i, counter, n_trials, deadline, halt, done, errors,
                                               os.getpid()), daemon=False)
             for i in range(workers)]
    for p in procs:
        p.start()
    seen, failures = 0, []

    def collect() -> None:
        while not errors.empty():
            failures.append(pickle.loads(errors.get()))
            halt.set()  # the others stop after their running trial

    try:
        while any(p.is_alive() for p in procs):
            if stop.requested:
                halt.set()
            for p in procs:
                p.join(timeout=0.2)
            collect()
            if done.value > seen:
                progress(done.value - seen)
                seen = done.value
    except KeyboardInterrupt:  # an interrupt without a stop request (the stop's handler never raises here): end now
        halt.set()
        for p in procs:
            p.kill()  # mid-write or not: the journal's torn-tail repair is made for it; the caller fails its trials
        for p in procs:
            p.join()
        raise
    collect()
    if done.value > seen:
        progress(done.value - seen)
    if failures:
        raise failures[0]
    return stop.requested


def fail_running(study: optuna.Study, storage: BaseStorage, spec: RunSpec, reason: str) -> int:
    """Mark FAIL, with `reason`, the trials this run left RUNNING (an interrupt between a trial's take and its
    tell; a killed worker's): in memory every RUNNING trial is this process's, elsewhere those of its run id."""
    study_id = storage.get_study_id_from_name(study.study_name)
    return sum(_fail(storage, study_id, t, reason)
               for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
               if spec.storage_url is None or t.user_attrs.get("run_id") == spec.run_id)


def trials_of_run(study: optuna.Study, run_id: str) -> int:
    return sum(t.user_attrs.get("run_id") == run_id for t in study.get_trials(deepcopy=False))
