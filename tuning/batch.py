"""Trials in batches: k trials drawn together, evaluated beside the drawing, told in trial order.

The command's own loop (one process, `--workers 1`) asks the sampler for `jobs` trials
in a row, so that each is drawn from the same finished trials, and hands them to helper
processes (`Helper`: a forked copy of this process with its integrators, that only
computes `Objective.evaluate(gains)`, a pure function of the gains), then records and
tells them in trial order. With the per-joint sampler this process draws the next batch
meanwhile (one helper runs the two trials of a batch in turn); with another sampler it
evaluates the batch's first trial itself. The trials, and
so the study, depend on `--seed` and `jobs` only: not on the number of cores, nor on
which process finished first; without helpers (no fork on this platform, or another
thread alive) the batch is evaluated here one trial after the other, to the same values.
(A helper that dies fails the trial it ran, which changes what is drawn after it.)

The command owns every trial (it labels them with its pid and beats their heartbeats);
a helper writes nothing. A helper ignores Ctrl-C and SIGTERM, which the command
handles: the first finishes the batch, the second aborts it (the helper is killed and
its trial marked FAIL, as the command's own). A helper dies with the command (Linux:
PR_SET_PDEATHSIG), and ends when its pipe closes.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing as mp
import os
import pickle
import signal
import socket
import subprocess
import sys
import warnings
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import optuna
from optuna.storages import BaseStorage
from optuna.trial import TrialState

from controllers import Gains
from model.errors import RunWarning
from model.interrupt import caused_by_interrupt

from .objective import Objective, TrialFailed
from .space import distributions, suggest
from .study import GracefulStop
from .workers import (
    Heartbeat,
    RunSpec,
    _die_with_parent,
    _portable,
    _tell,
    after_tell,
    reap_stale,
    start_method,
    take_trial,
    trial_labels,
)

IN_HELPER = "it was running in a helper process"  # after the stop's reason, of a trial a helper had
HELPER_DIED = "its helper process exited before finishing it"


def can_fork() -> bool:
    """Helpers are forked copies of this process (its integrators built), where workers.start_method forks
    (Linux, with no other thread alive: a forked child would inherit any lock a thread holds)."""
    return start_method() == "fork"


# A started helper: a fresh interpreter that reads the objective from its socket, not multiprocessing's spawn, which
# would import the caller's __main__ (a script without a main guard would run again in the helper)
_START = ("import signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); sys.path[:0] = sys.argv[3:]; "
          "from tuning.batch import _started_main; _started_main(int(sys.argv[1]), int(sys.argv[2]))")


class Helper:
    """A process that evaluates gain sets for the command: `submit(gains)`, then `result(stop)`.

    Forked where that is safe (`can_fork`): a copy of this process, ready at once. Elsewhere (a notebook kernel,
    another thread alive) a fresh interpreter started with the objective pickled: it is `ready()` once it has
    built its integrators (about a second), and until then the batch runs here, to the same values."""

    def __init__(self, objective: Objective, fork: bool = True) -> None:
        self.forked = fork
        self.pid: int | None = None
        if fork:
            ctx = mp.get_context("fork")
            self._conn, child = ctx.Pipe()
            self.proc = ctx.Process(target=_helper_main, args=(objective, child, os.getpid()), daemon=True)
            self.proc.start()
            child.close()
            self.pid, self._ready, self.error = self.proc.pid, True, None
            return
        mine, theirs = socket.socketpair()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _START, str(theirs.fileno()), str(os.getpid()), *_search_path()],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, start_new_session=True)  # no group signal
        except BaseException:
            mine.close()
            raise
        finally:
            theirs.close()
        self._conn = Connection(mine.detach())
        self.pid, self._ready, self.error = self.proc.pid, False, None
        self._conn.send(objective)  # about a kilobyte: within the socket's buffer, so this does not wait

    def ready(self) -> bool:
        """It has said it is ready (a started helper, once its integrators are built); False meanwhile, and for
        good when it could not start (`error` says why)."""
        if self._ready or self.error is not None:
            return self._ready
        try:
            if not self._conn.poll(0):
                if self.alive:
                    return False
                self.error = "it exited while starting"
                return False
            kind, what = self._conn.recv()
        except (EOFError, OSError):
            self.error = "it exited while starting"
            return False
        if kind == "ready":
            self._ready = True
        else:
            self.error = what
        return self._ready

    def submit(self, gains: Gains) -> bool:
        """Hand it a gain set; False when it is gone (its pipe is closed)."""
        try:
            self._conn.send(gains)
        except (OSError, ValueError):
            return False
        return True

    def result(self, stop: GracefulStop) -> tuple[str, Any]:
        """("ok", Evaluation), ("failed", reason) or ("error", pickled exception); ("died", reason) when the
        process is gone. Waits inside `stop.simulating()`: a second Ctrl-C raises KeyboardInterrupt here."""
        with stop.simulating():
            while not self._conn.poll(0.05):
                if not self.alive:
                    return "died", HELPER_DIED
                if stop.aborted:  # asked from another thread (tune's interrupt): no need to wait for the helper
                    raise KeyboardInterrupt
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            return "died", HELPER_DIED

    @property
    def alive(self) -> bool:
        return self.proc.is_alive() if self.forked else self.proc.poll() is None

    def close(self, kill: bool = False) -> None:
        """End the helper: at once (`kill`, an abort, or one still starting), or when it has read the end of its
        pipe."""
        kill = kill or not self._ready
        if kill and self.alive:
            self.proc.kill()
        with contextlib.suppress(OSError, ValueError):
            if not kill:
                self._conn.send(None)  # the end: it exits
            self._conn.close()
        join = self.proc.join if self.forked else self.proc.wait
        with contextlib.suppress(subprocess.TimeoutExpired):
            join(timeout=5)
        if self.alive:
            self.proc.kill()
            join()


def _search_path() -> list[str]:
    """This process's import path, for a started helper (a notebook's folder, a path a script inserted)."""
    return [p if p else os.getcwd() for p in sys.path]


def _helper_main(objective: Objective, conn, parent: int) -> None:
    _die_with_parent(parent)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # the command handles them (and kills this process to abort)
    _serve(objective, conn)


def _started_main(fd: int, parent: int) -> None:
    """A started helper: read the objective, build its integrators, say ready (or why not), then serve."""
    _die_with_parent(parent)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn = Connection(fd)
    try:
        objective = conn.recv()
        objective.prepare()
    except Exception as exc:  # a class this interpreter cannot import (defined in a notebook), a bug
        with contextlib.suppress(OSError):
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        os._exit(1)
    try:
        conn.send(("ready", os.getpid()))
    except OSError:  # the run ended while this one started
        os._exit(0)
    _serve(objective, conn)


def _serve(objective: Objective, conn) -> None:
    while True:
        try:
            gains = conn.recv()
        except (EOFError, OSError):
            os._exit(0)
        if gains is None:
            os._exit(0)
        try:
            out: tuple[str, Any] = ("ok", objective.evaluate(gains))
        except TrialFailed as exc:
            out = ("failed", str(exc))
        except Exception as exc:  # a bug: the command raises it once it has told the batch's trials
            out = ("error", _portable(exc))
        try:
            conn.send(out)
        except (EOFError, OSError):
            os._exit(0)


def in_main(objective: Objective) -> str | None:
    """The first class of `objective` defined in __main__ (a notebook's, a script's), which a started helper
    cannot import; None when there is none."""
    found: list[str] = []

    class Finder(pickle.Pickler):
        def persistent_id(self, obj):
            cls = obj if isinstance(obj, type) else type(obj)
            if not found and getattr(cls, "__module__", None) == "__main__":
                found.append(cls.__qualname__)
            return None

    try:
        Finder(io.BytesIO()).dump(objective)
    except Exception as exc:  # it does not pickle at all: no helper can have it
        return f"{type(objective).__name__} (it does not pickle: {type(exc).__name__}: {exc})"
    return found[0] if found else None


def start_helpers(objective: Objective, n: int) -> list[Helper]:
    """n helpers: forked where that is safe, else started (a notebook kernel, another thread alive); none where they
    cannot reach the objective (a class defined in __main__), or as many as could be started (a fork refused: out
    of memory or processes). Fewer than n: one RunWarning says so, and the batch is evaluated here, to the same
    values."""
    helpers: list[Helper] = []
    if n <= 0:
        return helpers
    fork = can_fork()
    why = None if fork else (f"{cls} is defined in __main__, which a helper process cannot import"
                             if (cls := in_main(objective)) else None)
    if why is None:
        for _ in range(n):
            try:
                helpers.append(Helper(objective, fork))
            except Exception as exc:  # out of processes or memory; an objective that does not pickle
                why = f"a helper process could not start ({type(exc).__name__}: {exc})"
                break
    if why is not None:
        warn_in_process(why)
    return helpers


def warn_in_process(why: str) -> None:
    warnings.warn(f"jobs: {why}; the batch's trials run in this process, one after another (the same trials, on "
                  "one core)", RunWarning, stacklevel=3)


def run_batches(study: optuna.Study, storage: BaseStorage, spec: RunSpec, claim: Callable[[], bool],
                stop: GracefulStop, helpers: list[Helper], jobs: int, on_done: Callable[[], None] = lambda: None,
                callbacks: tuple[Callable, ...] = (), pids: set[int] | None = None) -> bool:
    """Claim up to `jobs` slots, draw their trials, evaluate them at once (in `helpers`, and here), tell them in
    order; repeat. Returns True when interrupted (as workers.run_trials).

    With a sampler that draws without a trial (`draw`: the per-joint sampler) the next batch is drawn while the
    helpers evaluate this one, from the trials finished before it (so one batch behind), and every trial of a
    batch goes to a helper, in turn; otherwise a batch is drawn once the one before is told, and this process
    evaluates its first trial. Either way the draws do not depend on the helpers: without them (or while a started
    helper is not ready yet) the batch is evaluated here, one trial after the other, to the same values. `pids`
    collects the processes that evaluated a trial."""
    pids = set() if pids is None else pids
    obj = spec.objective
    beats = spec.storage_url is not None
    attrs = trial_labels(spec)
    dists = distributions(obj.controller)
    draw = getattr(study.sampler, "draw", None)
    ahead = draw is not None
    live = list(helpers)  # the living ones, as of each batch

    def claim_batch() -> int:
        k = 0
        while k < jobs and not stop.requested and claim():
            k += 1
        return k

    running = [-1]  # the batch's trial being evaluated in this process (its draws are counted here)

    def here(i: int, gains: Gains) -> tuple[str, Any]:
        obj.draws_completed = 0
        running[0] = i  # left set by an abort: the handler reads it
        try:
            with stop.simulating():
                ev = obj.evaluate(gains)
        except TrialFailed as exc:
            running[0] = -1
            return "failed", str(exc)
        running[0] = -1
        pids.add(os.getpid())
        return "ok", ev

    def finish(trial: optuna.Trial, outcome: tuple[str, Any]) -> None:
        kind, what = outcome
        number = trial.number
        if kind == "ok":
            frozen = _tell(study, trial, number, spec, values=obj.record(trial, what, spec.multi_objective))
            after_tell(study, frozen, callbacks, stop)
            return
        with contextlib.suppress(Exception):  # a trial another worker reaped meanwhile refuses its attributes
            trial.set_user_attr("fail_reason", what)
        _tell(study, trial, number, spec, state=TrialState.FAIL)

    try:
        if beats:
            reap_stale(study, storage, spec.grace, live_run=spec.run_id)
        k = claim_batch()
        drawn = [draw(study, dists) for _ in range(k)] if ahead else [None] * k
        while k:
            trials = [take_trial(study, storage, attrs, dists, beats, p) for p in drawn]
            gains = [suggest(t, obj.controller) for t in trials]
            outcomes: list[tuple[str, Any] | None] = [None] * k
            errors: list[BaseException] = []
            with contextlib.ExitStack() as beating:
                if beats:
                    for t in trials:
                        beating.enter_context(Heartbeat(t, spec.heartbeat, spec.storage_url))
                # drawn ahead: this process draws the next batch meanwhile, the helpers run all of this one (in
                # turn: one helper takes both trials of a batch of two, while this process draws the next two)
                first = 0 if ahead else 1
                for h in [h for h in live if not h.ready() and h.error is not None]:
                    warn_in_process(f"a helper process could not start ({h.error})")
                    live.remove(h)
                    h.close(kill=True)
                live[:] = [h for h in live if h.alive]
                ready = [h for h in live if h.ready()]  # a started one is not, for its first second
                away = {i: ready[(i - first) % len(ready)] for i in range(first, k)} if ready else {}
                for i, h in list(away.items()):
                    if not h.submit(gains[i]):  # gone while idle: its trials run here
                        away = {j: g for j, g in away.items() if g is not h}
                        if h in live:
                            live.remove(h)
                try:
                    nk = claim_batch() if ahead else 0
                    nxt = [draw(study, dists) for _ in range(nk)]  # from the trials finished before this batch
                    dead: list[Helper] = []
                    for i in range(k):
                        if i in away and away[i] not in dead:
                            outcomes[i] = away[i].result(stop)
                            if outcomes[i][0] in ("ok", "failed"):
                                pids.add(away[i].pid)
                            if outcomes[i][0] == "died":  # in this trial: the ones queued after it run here
                                dead.append(away[i])
                                live.remove(away[i])
                    for i in range(k):  # no helper for it (or one that died first): here, in order
                        if outcomes[i] is None:
                            outcomes[i] = here(i, gains[i])
                except BaseException as exc:  # the abort, or an error here: the batch's unfinished trials end FAIL
                    mine = running[0]
                    for h in away.values():
                        h.close(kill=True)
                        if h in live:
                            live.remove(h)
                    abort = caused_by_interrupt(exc)
                    for i, t in enumerate(trials):
                        if outcomes[i] is not None:
                            continue
                        if i == mine and abort:  # as workers.run_trials records it: how far it got
                            with contextlib.suppress(Exception):
                                t.set_user_attr("draws_completed", obj.draws_completed)
                                t.set_user_attr("draws", obj.n_draws)
                        why = (f"{stop.trial_reason()}: {IN_HELPER}" if i in away else stop.trial_reason()) \
                            if abort else f"{type(exc).__name__}: {exc}"
                        outcomes[i] = ("aborted", why)
                    for t, outcome in zip(trials, outcomes, strict=True):
                        with contextlib.suppress(Exception):  # the error, not a second one, goes on
                            finish(t, outcome)
                    if abort and not isinstance(exc, KeyboardInterrupt):
                        raise KeyboardInterrupt from exc
                    raise
            for i, (kind, what) in enumerate(outcomes):
                if kind == "error":  # a bug in a helper: its trial fails with it, and the command stops on it
                    errors.append(pickle.loads(what))
                    outcomes[i] = ("failed", f"{type(errors[-1]).__name__}: {errors[-1]}")
            for t, outcome in zip(trials, outcomes, strict=True):
                finish(t, outcome)
                on_done()
            if errors:
                raise errors[0]
            if stop.requested:
                break
            if beats:
                reap_stale(study, storage, spec.grace, live_run=spec.run_id)
            if ahead:
                k, drawn = nk, nxt
            else:
                k = claim_batch()
                drawn = [None] * k
    except KeyboardInterrupt:
        if stop.aborted:  # the stop's own abort: the run ends here, as asked
            return True
        raise  # an interrupt without a request: the caller's (tuning.job.execute)
    return stop.requested
