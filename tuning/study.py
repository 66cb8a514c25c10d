"""Study plumbing: names, samplers, resumption, graceful stop, export."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from dataclasses import dataclass, field

import numpy as np
import optuna
from optuna.trial import TrialState

from controllers import Gains
from model import DeltaParams
from model.errors import InputError

from .gains_io import GainsFile
from .jointwise import JointwiseSampler
from .objective import scenario_metrics
from .space import params_to_gains
from .storage import display_url

SAMPLERS = ("joints", "tpe", "cmaes", "random", "nsga2")
CONSTRAINT_AWARE = ("joints", "tpe", "nsga2")  # CMA-ES and random sample blind to constraints
MULTI_OBJECTIVE = ("tpe", "nsga2", "random")


def derived_seed(seed: int | None, n_existing: int, worker: int = 0) -> int | None:
    """A sampler seed from the user's seed and the trials already in the study (and the worker)."""
    if seed is None:
        return None
    return int(np.random.SeedSequence([int(seed), int(n_existing), int(worker)]).generate_state(1)[0])


def make_sampler(name: str, seed: int | None, multi_objective: bool, n_params: int) -> optuna.samplers.BaseSampler:
    if name == "joints":  # a TPE per joint (tuning/jointwise.py); single objective only
        if multi_objective:
            raise InputError("sampler: 'joints' is single-objective only (use tpe, nsga2 or random)",
                             names=("sampler",))
        return JointwiseSampler(seed=seed, n_startup_trials=10)
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=10, multivariate=True)
    if name == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, n_startup_trials=1, warn_independent_sampling=False)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed, population_size=max(8, min(50, 2 * n_params)))
    raise InputError(f"sampler: expected one of {', '.join(SAMPLERS)}, got {name!r}", names=("sampler",))


def feasible(t: optuna.trial.FrozenTrial) -> bool:
    return all(v <= 0.0 for v in t.constraints.values())


def trial_seconds(t: optuna.trial.FrozenTrial) -> float:
    """How long the trial's own evaluation took (s); 0 for a trial not started or not finished."""
    if t.datetime_start is None or t.datetime_complete is None:
        return 0.0
    return max((t.datetime_complete - t.datetime_start).total_seconds(), 0.0)


def best_trial(study: optuna.Study, multi_objective: bool | None = None) -> optuna.trial.FrozenTrial | None:
    """The best feasible complete trial (Optuna's constraint-aware `best_trial`); for several
    objectives, the trial of the feasible Pareto front (`best_trials`) with the least sum."""
    multi = len(study.directions) > 1 if multi_objective is None else multi_objective
    try:
        if not multi:
            return study.best_trial
        front = study.best_trials
    except ValueError:  # no complete trial, or none feasible
        return None
    return min(front, key=lambda t: (sum(t.values), t.number)) if front else None


def pareto_front(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return sorted(study.best_trials, key=lambda t: t.values[0])


def least_violating(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    """The complete trial with the smallest total violation (then the smallest value)."""
    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not done:
        return None
    return min(done, key=lambda t: (sum(max(v, 0.0) for v in named_constraints(t).values()), sum(t.values)))


def named_constraints(t: optuna.trial.FrozenTrial) -> dict[str, float]:
    """The constraints by their names (`s2_rms_1`, ...), without the unnamed copy kept for the dashboard."""
    return {k: v for k, v in t.constraints.items() if not k.isdigit()}


def record_best(study: optuna.Study, best: optuna.trial.FrozenTrial | None) -> None:
    """The tool's best feasible trial as a study user attribute: optuna-dashboard shows study attributes,
    while its best-trial card ignores constraints (it reads storage.get_best_trial())."""
    study.set_user_attr("best_feasible_trial", None if best is None else
                        {"number": int(best.number), "value": float(sum(best.values))})


def counts(study: optuna.Study) -> dict[str, int]:
    trials = study.get_trials(deepcopy=False)
    return {s.name.lower(): sum(t.state == s for t in trials) for s in
            (TrialState.COMPLETE, TrialState.FAIL, TrialState.PRUNED, TrialState.RUNNING)}


def export(
    path, study: optuna.Study, trial: optuna.trial.FrozenTrial, problem, storage_url: str,
    params: DeltaParams | None = None, requirements: list[dict] | None = None, feasible: bool = True,
) -> GainsFile:
    """The trial's gains and how they were tuned: the problem's fields (`Problem.tuned`), then what the trial
    and study give. requirements: one entry per requirement with the value the gains achieved (the verdict
    table's rows); feasible: whether they meet them all."""
    gains: Gains = params_to_gains(problem.controller, trial.params)
    tuned = problem.tuned()
    tuned.update({
        "value": float(sum(trial.values)),
        "per_scenario": {int(s): float(scenario_metrics(trial, s)["value"]) for s in problem.scenarios},
        "study": study.study_name,
        "storage": display_url(storage_url),  # the file is shared and committed: never the password
        "trial": int(trial.number),
        "trials_complete": counts(study)["complete"],
        "meets_requirements": bool(feasible),
        "requirements": requirements or [],
    })
    gf = GainsFile(problem.controller, gains, tuned, params or DeltaParams())
    gf.write(path)
    return gf


@dataclass
class GracefulStop:
    """A graceful stop: the first request finishes the running trial, then stops; a second aborts the running
    trial, which Optuna marks FAIL. The abort is raised only inside a simulation (see `simulating`), never in the
    middle of a storage write.

    A caller passes one to `tune(stop=...)` and calls `request()` (from a GUI's stop button, its own signal
    handler or another thread). Used as a context manager in the main thread, it installs itself as the SIGINT
    and SIGTERM handler (what the commands do) and restores the previous handlers on exit unless `restore` is
    False.

    Attributes
    ----------
    requested, aborted : bool
        A stop was requested; a second request aborted the running trial.
    restore : bool
        Restore the previous signal handlers on exit (False for a command: a late signal then only sets a flag).
    quiet : bool
        Say nothing on a request (worker processes: the command says it once).
    """

    requested: bool = False
    aborted: bool = False
    in_simulation: bool = False
    restore: bool = True  # False for a CLI: a late signal then only sets a flag while the process ends
    quiet: bool = False  # worker processes: the command itself says it once (Ctrl-C reaches the whole group)
    causes: list[str] = field(default_factory=list)  # what requested, in order (abort_reason)
    interrupted: bool = False  # a KeyboardInterrupt reached tune (interrupt)

    @contextlib.contextmanager
    def simulating(self):
        if self.aborted:
            raise KeyboardInterrupt
        self._sim_thread = threading.get_ident()  # the only thread an abort may be raised in
        self.in_simulation = True
        try:
            yield
        except Exception:
            # the abort raised from the handler can surface as another error when it lands inside
            # CasADi (a RuntimeError from IDAS, a SystemError from a DM conversion): it is the abort
            if self.aborted:
                raise KeyboardInterrupt from None
            raise
        finally:
            self.in_simulation = False
        if self.aborted:
            raise KeyboardInterrupt

    def __enter__(self) -> GracefulStop:
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self.restore:
            for sig, h in self._old.items():
                signal.signal(sig, h)

    def request(self, cause: str = "stop.request()") -> None:
        """What a Ctrl-C does: the first stops after the running trial, the second aborts it (raised only inside a
        simulation of this thread). A caller with its own signal handling, or a GUI's stop button, calls this;
        `cause` names the request in the aborted trial's reason (`abort_reason`)."""
        self.causes.append(cause)
        if self.requested:
            self.aborted = True
            if self.in_simulation and getattr(self, "_sim_thread", None) == threading.get_ident():
                raise KeyboardInterrupt  # CasADi turns it into a failed IDAS call
            # from another thread: the running simulation sees `aborted` when it returns (simulating's check)
            return
        self.requested = True

    def _handle(self, signum, frame) -> None:
        """The installed signal handler (the command's): says what the first Ctrl-C does."""
        first = not self.requested
        self.request(SIGNAL_NAMES.get(signum, f"signal {signum}"))
        if first and not self.quiet:
            print("\nstopping after the running trial(s) (press Ctrl-C again to abort them)", file=sys.stderr,
                  flush=True)

    def abort_reason(self) -> str:
        """The reason an aborted trial records: what asked to stop, then what aborted it (e.g. `aborted by a second
        Ctrl-C (SIGINT)`, `aborted by SIGTERM after Ctrl-C (SIGINT)`)."""
        causes = self.causes
        if len(causes) < 2:
            return "aborted by a stop request"
        first, second = causes[0], causes[1]
        return f"aborted by a second {second}" if first == second else f"aborted by {second} after {first}"

    def interrupt(self) -> None:
        """A KeyboardInterrupt that reached `tune` (a notebook kernel's interrupt, Python's own SIGINT handler): the
        running trial ends at once, as with an abort, failed as interrupted (from another thread: the running
        simulation stops at its end)."""
        self.interrupted = True
        if not self.requested:
            self.request("KeyboardInterrupt")
        self.request("KeyboardInterrupt")

    def trial_reason(self) -> str:
        """Why a trial that a KeyboardInterrupt ended is FAIL: an interrupt that came without a request (a notebook
        kernel's interrupt, Python's own SIGINT handler), else the abort (a second request)."""
        return INTERRUPTED if self.interrupted or not self.aborted else self.abort_reason()


SIGNAL_NAMES = {signal.SIGINT: "Ctrl-C (SIGINT)", signal.SIGTERM: "SIGTERM"}
INTERRUPTED = "interrupted (KeyboardInterrupt)"  # a KeyboardInterrupt without a stop request: a kernel's interrupt

