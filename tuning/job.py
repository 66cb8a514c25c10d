"""`tune(problem, ...) -> TuningResult`: the main job as a library call.

It creates or continues the study, runs the trials (in this process or in worker
processes), optionally refines the best with IPOPT, and replays the best feasible
trial for the verdict. It prints nothing and writes no file: no signal handler,
Optuna's verbosity, tqdm's monitor or a warnings filter is touched, and the study
lives in memory unless a storage is given. A graceful stop is an object the caller
passes in (`GracefulStop`; the commands install its signal handlers).
`tuning.search` is the command on top: it parses, calls, reports and exports.
"""

from __future__ import annotations

import dataclasses
import math
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import optuna
import pandas as pd
from optuna.exceptions import DuplicatedStudyError
from optuna.study import StudyDirection
from optuna.trial import TrialState

from controllers import Gains, get_controller
from controllers.closed_loop import SimulationError, thread_loops, using_loops
from model import DeltaParams
from model.errors import InputError, RunError
from model.interrupt import run_to_end

from .batch import run_batches, start_helpers
from .objective import Objective, scenario_metrics
from .problem import Problem
from .progress import progress_bar
from .refine import check_refine, refine_search
from .space import SPACES, gains_to_params, params_to_gains
from .storage import (
    DEFAULT_STORAGE,
    check_storage,
    display_url,
    held_at_warning,
    open_storage,
    storage_path,
    study_names,
)
from .study import (
    CONSTRAINT_AWARE,
    MULTI_OBJECTIVE,
    SAMPLERS,
    GracefulStop,
    best_trial,
    export,
    feasible,
    least_violating,
    record_best,
    trial_seconds,
)
from .verdict import plain, verdict_rows, verdict_table
from .workers import (
    RunSpec,
    fail_running,
    open_study,
    reap_stale,
    reap_unlabelled,
    run_parallel,
    run_trials,
    trials_of_run,
    unlabelled,
)


@dataclass(frozen=True)
class RunDefaults:
    """The defaults of a tuning run, shared by `tune` and every command that tunes (one table)."""

    trials: int = 240  # in the wall time the 200 one-at-a-time trials of the earlier default took (docs/tuning.md)
    sampler: str | None = None  # joints; nsga2 with several objectives
    workers: int = 1
    jobs: int = 2  # trials drawn and evaluated at once by the command's own loop (two cores)
    refine: int = 0
    heartbeat: float = 2.0  # s, between worker heartbeats
    grace: float = 10.0  # s, without a heartbeat before a RUNNING trial counts as dead


RUN = RunDefaults()
CREATION_WAIT = 2.0  # s: at most this long for a new study's config (_open_or_create)


def _run(flag: str | None, **kwargs) -> dict:
    """A SearchConfig field's metadata: its command-line flag (None: none) and argparse's keywords (the field's
    default is the flag's default unless `default` is given)."""
    return {"flag": flag, "kwargs": kwargs}


@dataclass
class SearchConfig:
    """One tuning job: the Problem and how to run it (what `python -m tuning.search` parses its flags into).

    The fields are the run options' one table: each carries its flag and help (`run_options`), and `tune` takes
    its defaults from `RUN`. Units in the help texts."""

    problem: Problem
    trials: int = field(default=RUN.trials, metadata=_run(
        "--trials", type=int, metavar="N", group="count",
        help="new trials this command runs, in total (0: export only; --refine adds its own trials)"))
    total: int | None = field(default=None, metadata=_run(
        "--total", type=int, metavar="N", group="count",
        help="run until the study holds N trials in total (finishes an interrupted job)"))
    timeout: float | None = field(default=None, metadata=_run(
        "--timeout", type=float, metavar="S",
        help="stop after this many seconds (default: no limit): the search's trials, and a --refine after them "
             "(the search then gets what --refine-time leaves, by default half)"))
    sampler: str | None = field(default=RUN.sampler, metadata=_run(
        "--sampler", choices=SAMPLERS,
        help="Optuna sampler: joints (a TPE per joint, on that joint's share of the cost and its own requirements; "
             "docs/tuning.md), tpe (one TPE on all gains), cmaes, random or nsga2 (default joints; nsga2 with "
             "--multi-objective)"))
    seed: int | None = field(default=None, metadata=_run(
        "--seed", type=int,
        help="seed of the sampler, and of the random disturbance and the robust draws unless --disturbance-seed or "
             "--robust-seed says otherwise (default: none, and 0 for those two)"))
    storage: str | None = field(default=DEFAULT_STORAGE, metadata=_run(  # None: in memory (tune's default)
        "--storage", metavar="URL",
        help="Optuna storage: journal:PATH (a journal file, safe for several processes on one host), "
             "sqlite:///PATH or postgresql://... (several hosts)"))
    study: str | None = field(default=None, metadata=_run(
        "--study", metavar="NAME", help="study name (default derived, e.g. bsmc-s2-ise)"))
    export: str | None = field(default=None, metadata=_run(
        "--export", metavar="PATH.yaml",
        help="gains YAML to write (default runs/<study>.yaml; <name>.infeasible.yaml when no trial meets the "
             "requirements)"))
    summary: bool = field(default=True, metadata=_run(
        "--no-summary", action="store_false", help="skip the baseline-against-best replay table"))
    workers: int = field(default=RUN.workers, metadata=_run(
        "--workers", type=int, metavar="N", help="worker processes on this machine (each its own integrator)"))
    jobs: int = field(default=RUN.jobs, metadata=_run(
        "--jobs", type=int, metavar="K",
        help="trials drawn together, run by K-1 helper processes beside this one (with the joints sampler it "
             "draws the next K meanwhile), told in order; with one worker (docs/tuning.md). --seed gives the "
             "same trials for the same K, on any number of cores"))
    heartbeat: float = field(default=RUN.heartbeat, metadata=_run(
        "--heartbeat", type=float, metavar="S", help="seconds between worker heartbeats"))
    grace: float = field(default=RUN.grace, metadata=_run(
        "--grace", type=float, metavar="S",
        help="seconds without a heartbeat before a RUNNING trial counts as dead and is marked FAIL"))
    refine: int = field(default=RUN.refine, metadata=_run(
        "--refine", nargs="?", const=1, type=int, metavar="N",
        help="after the search, refine the best N feasible trials with IPOPT on smooth forms of the cost and "
             "requirements, each refined point a trial of the study (N = 1 without a number; 0: off; scenarios 1 "
             "and 2 only; docs/refine.md)"))
    refine_time: float | None = field(default=None, metadata=_run(
        "--refine-time", type=float, metavar="S",
        help="wall-time budget of --refine in seconds, building its model included (default: as long as the "
             "search's trials took in this run; with --trials 0, the study's trials' durations; never past "
             "--timeout; below 10 s nothing is refined)"))
    progress: bool = field(default=True, metadata=_run(None))  # a progress bar on stderr

    def __post_init__(self) -> None:
        if not isinstance(self.problem, Problem):
            raise InputError(f"problem: expected a tuning.Problem, got {type(self.problem).__name__}",
                             names=("problem",))

    def validate(self) -> None:
        """Everything that can be checked before anything is created; the InputError names the field."""
        for name in ("trials", "total", "workers", "jobs"):
            v = getattr(self, name)
            if (v is not None or name != "total") and (isinstance(v, bool) or not isinstance(v, int)):
                raise InputError(f"{name}: expected a whole number, got {v!r}", names=(name,))
        for name, ok, what in (("trials", self.trials >= 0, "0 or more"),
                               ("total", self.total is None or self.total >= 0, "0 or more"),
                               ("workers", self.workers >= 1, "at least 1"),
                               ("jobs", self.jobs >= 1, "at least 1")):
            if not ok:
                raise InputError(f"{name}: expected {what}, got {getattr(self, name)}", names=(name,))
        if not (self.heartbeat > 0 and self.grace > self.heartbeat):
            raise InputError(f"heartbeat/grace: expected 0 < heartbeat < grace, got {self.heartbeat}, "
                             f"{self.grace}", names=("heartbeat", "grace"))
        if self.timeout is not None and not self.timeout > 0:
            raise InputError(f"timeout: expected a positive number of seconds, got {self.timeout}",
                             names=("timeout",))
        p = self.problem
        check_sampler(self.sampler_name, p.multi_objective)
        check_refine(self.refine, p.scenarios, p.multi_objective, p.robust, p.drive, self.refine_time, self.timeout)
        if self.storage is not None:
            check_storage(self.storage)

    @property
    def sampler_name(self) -> str:
        return sampler_name(self.sampler, self.problem.multi_objective)

    @property
    def controller(self) -> str:
        return self.problem.controller

    def objective(self) -> Objective:
        return self.problem.objective()


def run_options() -> list[dataclasses.Field]:
    """The SearchConfig fields a command takes as flags, in their order (metadata: flag, argparse keywords)."""
    return [f for f in dataclasses.fields(SearchConfig) if f.metadata.get("flag")]


def run_flags() -> dict[str, str]:
    """SearchConfig field -> its flag."""
    return {f.name: f.metadata["flag"] for f in run_options()}


def sampler_name(sampler: str | None, multi_objective: bool) -> str:
    return sampler or ("nsga2" if multi_objective else "joints")


def check_sampler(name: str, multi_objective: bool) -> None:
    if multi_objective and name not in MULTI_OBJECTIVE:
        raise InputError(f"multi_objective: sampler {name!r} is single-objective only "
                         f"(use one of {', '.join(MULTI_OBJECTIVE)})", names=("multi_objective",))


def replay_violates(rows: list[dict] | None) -> bool:
    """The 1 ms verdict replay found a requirement violated (no rows: it did not run)."""
    return any(r["verdict"] == "violated" for r in rows or [])


def _create_study(storage, directions: list[StudyDirection], name: str) -> None:
    """Create the study through the storage's own call (optuna.create_study would log it), with its INFO line
    held back: a library call prints nothing. Raises DuplicatedStudyError when the name exists."""
    with held_at_warning(type(storage).__module__):
        storage.create_new_study(directions, name)


def _open_or_create(cfg: SearchConfig, storage, name: str) -> tuple[optuna.Study, int]:
    """The study and the trials it held before this command; a new one gets its baseline trial and config.

    Safe for two commands starting on one new study at once. Creating a name is the one atomic step both
    storages give (the journal: the first CREATE_STUDY record in the file wins; an RDB: the unique study
    name), so only the command whose create_study succeeds enqueues the baseline; the other gets
    DuplicatedStudyError and loads the study. The creator records the config after the baseline: a study
    with its config has its baseline, and one without a config holding at most one WAITING trial may be
    being created this instant, so it gets --grace s to record its config before the check (a study from
    elsewhere, which has none, is then taken unchecked, as it always was)."""
    cc = cfg.problem.config()
    baseline = gains_to_params(cfg.controller, get_controller(cfg.controller).default_gains())
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        directions = [StudyDirection.MINIMIZE] * (len(cfg.problem.scenarios) if cfg.problem.multi_objective else 1)
        try:
            _create_study(storage, directions, name)
        except DuplicatedStudyError:  # another command created it after our load_study
            study = optuna.load_study(study_name=name, storage=storage)
        else:
            study = optuna.load_study(study_name=name, storage=storage)
            study.enqueue_trial(baseline, user_attrs={"baseline": True})
            study.set_user_attr("config", cc)
            study.set_user_attr("sampler", cfg.sampler_name)
            return study, 0
    # its creator writes the baseline and config right after the study: a few ms, not --grace (a creator killed
    # in between must not hold every later run for --grace s)
    deadline, pause = time.monotonic() + min(cfg.grace, CREATION_WAIT), 0.01
    while (old := study.user_attrs.get("config")) is None and time.monotonic() < deadline:
        ts = study.get_trials(deepcopy=False)
        if len(ts) > 1 or any(t.state != TrialState.WAITING for t in ts):
            break  # trials have run: not a study being created
        time.sleep(pause)  # polls the storage, which has no notification
        pause = min(2 * pause, 0.2)
    if old is not None and {k: v for k, v in old.items() if v is not None} == {k: v for k, v in cc.items()
                                                                             if v is not None}:
        old = cc  # a field added since, at its default (None), is the same objective
    if old is not None and old != cc:
        was, now = old.get("trajectory"), cc.get("trajectory")
        if was != now and all(isinstance(v, dict) and v.get("kind") == "table" for v in (was, now)):
            src = getattr(cfg.problem.trajectory, "source", "") or "the trajectory file"
            raise InputError(f"study: {name!r} was created for a path with sha256 {str(was.get('sha256'))[:12]}; "
                             f"{src} has changed since (sha256 {str(now.get('sha256'))[:12]}); choose another "
                             "study, or restore the file", names=("study",))
        diff = ", ".join(f"{k}: {_shown(old.get(k))} -> {_shown(v)}" for k, v in cc.items() if old.get(k) != v)
        raise InputError(f"study: {name!r} was created for another objective ({diff}); choose another study",
                         names=("study",))
    n_existing = len(study.get_trials(deepcopy=False))
    study.set_user_attr("sampler", cfg.sampler_name)
    if n_existing == 0:  # a study made elsewhere, or whose creator died before its baseline
        study.enqueue_trial(baseline, user_attrs={"baseline": True})
    return study, n_existing


def _shown(v) -> str:
    """A config value for a message: a recorded path by its name, not its rows."""
    return repr(v.get("name", v.get("kind"))) if isinstance(v, dict) and "kind" in v else repr(v)


def search_time_limit(cfg: SearchConfig) -> float | None:
    """The search's trials' share of the timeout in s: all of it, or with refine what refine_time leaves (by
    default half), so that the job ends by its timeout."""
    if not cfg.timeout or not cfg.refine:
        return cfg.timeout
    return cfg.timeout - cfg.refine_time if cfg.refine_time is not None else cfg.timeout / 2


def refine_budget(cfg: SearchConfig, study: optuna.Study, search_wall: float | None) -> tuple[float, str]:
    """The refinement's wall time in s, and the field that set it: refine_time, else as long as the search's
    trials took in this run (with no new trials, the summed durations of the study's own trials: evaluation time,
    which with several workers exceeds their wall time), and never past timeout."""
    limit = "refine_time"
    if cfg.refine_time is not None:
        budget = cfg.refine_time
    elif search_wall is not None:
        budget = search_wall
    else:
        budget = sum(trial_seconds(t) for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                     if t.user_attrs.get("source") != "refine")
    left = cfg.timeout - (search_wall or 0.0) if cfg.timeout else math.inf
    if left < budget:
        budget, limit = left, "timeout"
    return max(budget, 0.0), limit


def tuner_rows(obj: Objective, t: optuna.trial.FrozenTrial) -> list[dict]:
    """Without a replay: the requirements with the values the tuner itself read in the trial."""
    rows = []
    for s in obj.scenarios:
        bnd = obj.bounds(s)
        got = scenario_metrics(t, s)
        for metric, values in (("conv", got.get("conv")), ("rms", got.get("rms"))):
            for j in range(3):
                lim = float(bnd[metric][j])
                if math.isfinite(lim) and values is not None:
                    rows.append({"scenario": int(s), "metric": metric, "joint": j + 1, "value": values[j],
                                 "bound": lim, "source": "tuner"})
    return rows



@dataclass
class TuningResult:
    """What a tuning run found.

    Attributes
    ----------
    problem : Problem
        What the trials scored.
    study : optuna.Study
        The study (in memory unless a storage was given).
    best_trial : optuna.trial.FrozenTrial or None
        The best feasible complete trial in the tuner's own check (None: no trial meets the requirements).
    least_violating : optuna.trial.FrozenTrial or None
        Without a feasible trial, the complete trial closest to feasible.
    verdict_rows : list of dict or None
        The 1 ms replay of the exported trial against the baseline, one row per requirement and metric (SI
        units); None when the replay was not asked for, was interrupted or failed.
    interrupted, aborted : bool
        A stop was requested (the running trial finished), or a second one aborted the running trial.
    wall : float
        s, the trials of this run; `refine_wall`, `refine_budget`: s, the refinement's time and budget.
    n_run : int
        Trials this run asked for.
    """

    problem: Problem
    study: optuna.Study
    best_trial: optuna.trial.FrozenTrial | None
    least_violating: optuna.trial.FrozenTrial | None
    verdict_rows: list[dict] | None
    interrupted: bool
    aborted: bool
    wall: float
    n_run: int
    refine_wall: float = 0.0
    refine_budget: float | None = None
    storage_label: str = "in memory"  # the storage as shown (tuning.storage.display_url: no password)
    objective: Objective | None = field(default=None, repr=False)  # the one that scored this run's trials
    run_id: str = ""  # the `run_id` user attribute of this run's trials
    planned_total: int | None = None  # trials the study was to hold at the end of this run (`total=` finishes it)
    batch_pids: tuple[int, ...] = ()  # with jobs > 1: the processes that evaluated its trials (this one, helpers)

    @property
    def stopped_trials(self) -> list[optuna.trial.FrozenTrial]:
        """This run's trials that a stop or an interrupt ended FAIL (their `fail_reason` says which)."""
        return [t for t in self.study.get_trials(deepcopy=False, states=(TrialState.FAIL,))
                if t.user_attrs.get("run_id") == self.run_id
                and str(t.user_attrs.get("fail_reason", "")).startswith(("aborted", "interrupted"))]

    @property
    def replay_disagrees(self) -> bool:
        """The tuner found a feasible best, but the 1 ms replay of the verdict finds a requirement violated."""
        return self.best_trial is not None and replay_violates(self.verdict_rows)

    @property
    def feasible(self) -> bool:
        """A trial meets every requirement, in the tuner's check and in the replay (where it ran)."""
        return self.best_trial is not None and not self.replay_disagrees

    @property
    def exported(self) -> optuna.trial.FrozenTrial | None:
        """The trial `save` writes: the best feasible, else the least violating."""
        return self.best_trial or self.least_violating

    @property
    def gains(self) -> Gains | None:
        """The best feasible trial's gains (the controller's Gains object); None when none is feasible."""
        return params_to_gains(self.problem.controller, self.best_trial.params) if self.feasible else None

    @property
    def verdict(self) -> pd.DataFrame | None:
        """The verdict as data: one row per requirement and metric (the cost first), the exported trial's value
        against the baseline's and the bound (NaN: none), numbers in SI units (`unit` names it), and the verdict
        (better, same, worse, violated); None without a replay. `verdict_table()` is the printed form."""
        if self.verdict_rows is None or self.exported is None:
            return None
        label = f"trial {self.exported.number}"
        return pd.DataFrame([{"scenario": r["scenario"], "metric": r["metric"], "joint": r["joint"],
                              "unit": r["unit"], "value": float(r[label]), "baseline": float(r["baseline"]),
                              "bound": float(r["bound"]), "verdict": r["verdict"]} for r in self.verdict_rows])

    def verdict_table(self) -> pd.DataFrame | None:
        """The verdict as the command prints it: shown units in the column names (mrad, ms), rounded."""
        if self.verdict_rows is None or self.exported is None:
            return None
        return verdict_table(self.verdict_rows, f"trial {self.exported.number}")

    def save(self, path: str | Path, params: DeltaParams | None = None) -> Path:
        """Write the exported trial's gains YAML (what `python -m studies.simulate --gains` reads) to `path`;
        `tuned.meets_requirements` says whether they meet them. Raises ValueError with no trial to save."""
        t = self.exported
        if t is None:
            raise ValueError("no complete trial to save")
        path = Path(path)
        obj = self.objective or self.problem.objective()
        export(path, self.study, t, self.problem, self.storage_label,
               params=params if params is not None else self.problem.params,
               requirements=plain(self.verdict_rows, f"trial {t.number}") if self.verdict_rows
               else tuner_rows(obj, t), feasible=self.feasible)
        return path


def execute(cfg: SearchConfig, stop: GracefulStop, log: Callable[[str], None], callbacks: Iterable[Callable] = (),
            storage=None, terms: Mapping[str, str] | None = None) -> TuningResult:
    """The job itself (`tune` and `tuning.search` both run it): create or continue the study, run the trials,
    refine, choose the best and replay it. Writes nothing but the storage; `stop` is only read. terms: how the
    log lines name a SearchConfig field (a command: its flags; default the field's name)."""
    problem = cfg.problem
    obj = problem.objective()
    name = cfg.study or problem.study_name()
    if storage is None:
        if cfg.trials == 0 and cfg.total is None:  # export only: the study must exist; create nothing
            path = storage_path(cfg.storage)
            if (path is not None and not path.exists()) or name not in study_names(open_storage(cfg.storage,
                                                                                                   create=False)):
                raise InputError(f"trials 0: no study {name!r} in {display_url(cfg.storage)} to export from",
                                 names=("trials",))
        storage = open_storage(cfg.storage)
    study, n_existing = _open_or_create(cfg, storage, name)
    # --total counts what the study holds; an enqueued (WAITING) trial, such as the baseline of a new study or of
    # one whose creator died, is run by one of the slots without adding a trial
    held = study.get_trials(deepcopy=False)
    waiting = sum(t.state == TrialState.WAITING for t in held)
    n_run = cfg.trials if cfg.total is None else max(0, cfg.total - len(held) + waiting)
    planned = len(held) - waiting + n_run
    spec = RunSpec(cfg.storage, name, obj, cfg.sampler_name, cfg.seed, n_existing, cfg.problem.multi_objective,
                   run_id=uuid.uuid4().hex[:12], heartbeat=cfg.heartbeat, grace=cfg.grace,
                   n_params=3 * len(SPACES[cfg.controller]))
    study, storage = open_study(spec, storage=storage)  # with the worker-0 sampler
    shared = cfg.storage is not None
    orphans: set[int] = set()
    if shared:
        reap_stale(study, storage, spec.grace)
        orphans = unlabelled(study, storage)  # still so at the end: dead (reap_unlabelled)
    aware = "uses" if cfg.sampler_name in CONSTRAINT_AWARE else "ignores"
    jobs = cfg.jobs if cfg.workers == 1 else 1  # several workers: each runs its trials one at a time
    log(f"study {name!r} in {display_url(cfg.storage) if shared else 'memory'}: {n_existing} trials so far; "
        f"running {n_run} more with {cfg.sampler_name} ({aware} the requirements as constraints)"
        + (f" on {cfg.workers} worker processes" if cfg.workers > 1 else "")
        + (f", {jobs} at a time" if jobs > 1 and n_run > 1 else ""))

    obj.baseline()  # the requirements, once, before the clock starts (the workers inherit them)
    # forked before the progress bar, whose monitor thread would make a fork unsafe
    helpers = start_helpers(obj, jobs - 1) if jobs > 1 and n_run > 1 else []
    bar = None
    if cfg.progress and n_run:
        bar = progress_bar(n_run)

    def progress(n: int = 1) -> None:
        """Advance the bar; its 'best' follows every feasible improvement (the summary's rule: the least
        value, or sum of values, of a complete feasible trial)."""
        if bar is None:
            return
        # only the trials not looked at before: reading every trial's constraints after every trial grows with
        # the study (a 2000-trial run)
        for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):  # references, no copies
            if t.number not in looked and feasible(t):
                best_seen[:] = min(best_seen, [sum(t.values), t.number])
            looked.add(t.number)
        if best_seen[1] is not None:
            bar.set_postfix_str(f"best feasible {best_seen[0]:.5g} (trial {best_seen[1]})", refresh=False)
        bar.update(n)

    looked: set[int] = set()
    best_seen: list = [math.inf, None]

    callbacks = tuple(callbacks)
    t0 = time.perf_counter()
    search_timeout = search_time_limit(cfg)
    deadline = time.time() + search_timeout if search_timeout else float("inf")
    used = [0]

    def claim() -> bool:
        if used[0] >= n_run or time.time() > deadline:
            return False
        used[0] += 1
        return True

    cut = False  # a KeyboardInterrupt without a stop request ended the trials
    pids: set[int] = set()  # the processes that evaluated this run's batches (run_batches)

    def outcome(best, closest, rows, interrupted, aborted, refine_wall, budget) -> TuningResult:
        return TuningResult(problem, study, best, closest, rows, interrupted, aborted, wall, n_run, refine_wall,
                            budget, display_url(cfg.storage) if shared else "in memory", obj,  # no password
                            run_id=spec.run_id, planned_total=planned, batch_pids=tuple(sorted(pids)))

    try:  # the bar is closed whatever happens: an error's line must not land on the bar's
        interrupted = False
        if n_run and cfg.workers > 1:
            interrupted = run_parallel(spec, n_run, cfg.workers, search_timeout, stop, progress)
            reap_stale(study, storage, spec.grace, run_id=spec.run_id)  # the workers are gone
            missing = n_run - trials_of_run(study, spec.run_id)
            if missing > 0 and not interrupted and time.time() < deadline:
                used[0] = n_run - missing  # slots a dead worker claimed but never used
                interrupted = run_trials(study, storage, spec, claim, stop, progress, callbacks)
        elif n_run and jobs > 1:
            interrupted = run_batches(study, storage, spec, claim, stop, helpers, jobs, progress, callbacks, pids)
        elif n_run:
            interrupted = run_trials(study, storage, spec, claim, stop, progress, callbacks)
        if shared:
            reap_stale(study, storage, spec.grace, run_id=spec.run_id)
            reap_unlabelled(study, storage, orphans)
    except KeyboardInterrupt:
        cut = not stop.aborted
        if not cut:
            raise
    finally:
        for h in helpers:
            h.close(kill=stop.aborted or cut)
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    if cut:  # as Optuna's optimize: the study consistent (no trial of this run RUNNING), then the interrupt goes on
        fail_running(study, storage, spec, stop.trial_reason())
        best = best_trial(study, cfg.problem.multi_objective)
        if shared:
            record_best(study, best)
        raise Interrupted(outcome(best, None if best is not None else least_violating(study), None, True, False,
                                  0.0, None)) from None
    interrupted = interrupted or stop.requested
    # after the search, before the best is chosen, so that the export picks a better refined trial
    refine_wall, budget = 0.0, None
    if cfg.refine and not interrupted and not stop.aborted:
        budget, limit = refine_budget(cfg, study, wall if n_run else None)
        t_refine = time.perf_counter()
        refine_search(study, storage, spec, stop, cfg.refine, log, budget, (terms or {}).get(limit, limit))
        refine_wall = time.perf_counter() - t_refine
        interrupted = interrupted or stop.requested

    best = best_trial(study, cfg.problem.multi_objective)
    if shared:
        record_best(study, best)
    closest = None if best is not None else least_violating(study)
    chosen = best or closest
    rows = None
    if chosen is not None and cfg.summary and not stop.aborted:
        gains = params_to_gains(cfg.controller, chosen.params)
        try:
            with stop.simulating():  # a Ctrl-C here skips the table
                rows = verdict_rows(obj, gains, f"trial {chosen.number}")
        except KeyboardInterrupt:
            if not stop.aborted:  # no stop request (a kernel's interrupt): raised again, as in the trials
                raise Interrupted(outcome(best, closest, None, True, False, refine_wall, budget)) from None
            log("verdict table skipped (interrupted)")
            interrupted = True
        except SimulationError as exc:
            log(f"verdict table skipped: the replay failed ({exc})")
    if best is not None and replay_violates(rows):
        closest = best  # feasible in the tuner, not in the replay: the closest there is
    return outcome(best, closest, rows, interrupted, stop.aborted, refine_wall, budget)


class Interrupted(KeyboardInterrupt):
    """The KeyboardInterrupt that stopped `tune` (a notebook kernel's interrupt, a Ctrl-C without a handler): raised
    again, as Optuna's optimize does, once the study is consistent (the interrupted trial FAIL, its reason saying
    so, and no trial of the run RUNNING). `result` is what the run found up to then: a TuningResult with
    `interrupted` True and no verdict replay."""

    def __init__(self, result: TuningResult) -> None:
        n = len(result.study.trials)
        super().__init__(f"tune interrupted; study {result.study.study_name!r} holds {n} trial{'' if n == 1 else 's'}"
                         "; what it found is this exception's `result`")
        self.result = result


TUNE_TERMS = {"trials": "n_trials", "study": "study_name", "summary": "verdict"}  # SearchConfig -> tune's names


def tune(
    problem: Problem,
    *,
    n_trials: int = RUN.trials,
    timeout: float | None = None,
    storage: str | None = None,
    study_name: str | None = None,
    sampler: str | None = RUN.sampler,
    seed: int | None = None,
    workers: int = RUN.workers,
    jobs: int = RUN.jobs,
    refine: int = RUN.refine,
    callbacks: Iterable[Callable] = (),
    progress: bool = False,
    stop: GracefulStop | None = None,
    total: int | None = None,
    refine_time: float | None = None,
    heartbeat: float = RUN.heartbeat,
    grace: float = RUN.grace,
    verdict: bool = True,
) -> TuningResult:
    """Tune the gains of `problem.controller` for `problem`.

    Parameters
    ----------
    problem : Problem
        What a trial scores.
    n_trials : int
        New trials this call runs (0: only choose and replay the study's best). `total` instead: run until the
        study holds that many.
    timeout : float, optional
        s for the whole call (the search's trials get what `refine_time` leaves, by default half with refine).
    storage : str, optional
        An Optuna storage URL (journal:PATH, sqlite:///PATH, postgresql://...); None: in memory.
    study_name : str, optional
        Default `problem.study_name()`.
    sampler : {'joints', 'tpe', 'cmaes', 'random', 'nsga2'}, optional
        Default joints, a TPE per joint (nsga2 with several objectives).
    seed : int, optional
        The sampler's seed (the problem's own seeds are `Problem.disturbance_seed` and `robust_seed`). With one
        worker on a fresh study, the same seed (and `jobs`) gives the same trials.
    workers : int
        Worker processes (each its own integrators); more than one needs a storage they can all open.
    jobs : int
        With one worker: trials drawn together, run by `jobs` - 1 helper processes beside this one (which,
        with the default sampler, draws the next batch meanwhile), told in order. The trials depend on `seed`
        and `jobs`, not on the cores. Helpers are forked where that is safe, else started (a notebook kernel,
        another thread alive: a fresh interpreter, used once it is ready); where none can start, the batch runs
        here, to the same values, and one RunWarning says so.
    refine : int
        IPOPT from the best N feasible trials after the search (0: off; docs/refine.md).
    callbacks : iterable of callables
        callback(study, trial) after each trial of this process, as Optuna's optimize calls them (from the
        thread that runs the job, while the calling thread waits).
    progress : bool
        A progress bar: a widget in a Jupyter kernel with ipywidgets, else tqdm's bar on stderr.
    stop : GracefulStop, optional
        A graceful stop the caller controls (e.g. from its own signal handlers): `stop.request()` ends the run
        after the running trial, a second request aborts it.
    heartbeat, grace : float
        s between a running trial's heartbeats, and without one before another worker marks it FAIL.
    verdict : bool
        Replay the best trial against the baseline at 1 ms (the `verdict` table).

    Returns
    -------
    TuningResult

    Raises
    ------
    InputError
        A bad argument (the message names it), or a storage that cannot be used.
    Interrupted
        A KeyboardInterrupt (Ctrl-C, a notebook kernel's interrupt) stopped the run: the running trial is FAIL as
        interrupted, none is left RUNNING, and the exception's `result` is what the run found (docs/python.md,
        "Stopping"). The job runs in a thread of its own while this one waits, so the interrupt never lands inside
        CasADi or a storage write. One before the trials begin (while the integrators are built) is a plain
        KeyboardInterrupt: there is no result yet.
    """
    if not isinstance(problem, Problem):
        raise InputError(f"problem: expected a tuning.Problem, got {type(problem).__name__}", names=("problem",))
    if workers > 1 and storage is None:
        raise InputError("workers: several worker processes need a storage they can all open (storage=...); "
                         "an in-memory study lives in this process only", names=("workers",))
    cfg = SearchConfig(problem, trials=n_trials, total=total, timeout=timeout, sampler=sampler, storage=storage,
                       study=study_name, summary=verdict, workers=workers, jobs=jobs, heartbeat=heartbeat,
                       grace=grace, seed=seed, progress=progress, refine=refine, refine_time=refine_time)
    try:
        cfg.validate()
        mem = None
        if storage is None:
            from optuna.storages import InMemoryStorage

            mem = InMemoryStorage()
        stop = stop or GracefulStop()
        return run_stoppable(lambda: execute(cfg, stop, lambda _: None, callbacks, storage=mem), stop)
    except (InputError, RunError) as exc:  # said in this function's own argument names
        raise exc.said_in(TUNE_TERMS) from None


def run_stoppable(job: Callable[[], TuningResult], stop: GracefulStop) -> TuningResult:
    """job() in a thread of its own while this one waits: a KeyboardInterrupt here (a kernel's interrupt, a
    Ctrl-C without a handler) can then only land in the waiting, never inside CasADi (which takes it for a failed
    call) or a storage write. It asks the job to stop at once (`GracefulStop.interrupt`: the running simulation
    ends, its trial is failed as interrupted, no verdict replay), waits for it, and raises `Interrupted` with its
    result. A KeyboardInterrupt here before the job started raises as it is."""
    box: dict = {}
    loops = thread_loops()  # the caller's loops and integrators, built once per thread (shared_loop)

    def body() -> None:
        try:
            with using_loops(loops):
                box["value"] = job()
        except BaseException as exc:  # handed to the caller
            box["error"] = exc

    def on_interrupt() -> None:
        stop.interrupt()  # the job sees it at its running simulation's end

    interrupted = False
    try:
        run_to_end(body, "delta-tune", on_interrupt)  # raises the first interrupt once the job has ended
    except KeyboardInterrupt:
        if not box:  # it never started
            raise
        interrupted = True
    if "error" in box:
        raise box["error"]
    res = box["value"]
    if interrupted:
        res.interrupted, res.aborted = True, False  # interrupted, not a second stop request
        raise Interrupted(res)
    return res
