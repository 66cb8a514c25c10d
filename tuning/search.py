"""`python -m tuning.search`: tune a controller's gains with Optuna and export them to YAML.

Every trial must meet the design requirements (tuning/requirements.py: by default no
worse than the default gains on convergence time, RMS error after 1 s and peak
command, per joint and scenario); the best feasible trial is exported, and the
command ends with a verdict table against the baseline. Re-running the same command
continues the same study. Ctrl-C (or SIGTERM) stops after the running trial; a
second Ctrl-C aborts it. Either way no trial is left RUNNING and the best gains so
far are exported.

`run_search(SearchConfig) -> SearchResult` is the same job as a function (what
`studies.fair` and `studies.bench` call); `main` parses, calls it and prints.
"""

from __future__ import annotations

import math
import signal
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import optuna
import pandas as pd
from optuna.trial import TrialState
from tqdm import tqdm

from controllers.closed_loop import SimulationError
from model.errors import InputError

from .cli import ArgumentParser, run_cli
from .objective import Objective
from .paths import check_output_file
from .problem import Problem, ProblemError, add_problem_options, flag_of, problem_from_args
from .refine import check_refine, refine_search  # --refine
from .requirements import EXAMPLE, Requirement, load_requirements, parse_requirement
from .space import SPACES, gains_to_params, params_to_gains
from .storage import DEFAULT_STORAGE, check_storage, client_commands, open_storage, storage_path, study_names
from .study import (
    CONSTRAINT_AWARE,
    MULTI_OBJECTIVE,
    SAMPLERS,
    GracefulStop,
    best_trial,
    counts,
    export,
    feasible,
    least_violating,
    named_constraints,
    pareto_front,
    record_best,
    trial_seconds,
)
from .tables import format_table
from .verdict import plain, verdict_rows, verdict_table, violations_text
from .workers import RunSpec, open_study, reap_stale, run_parallel, run_trials, trials_of_run


@dataclass
class SearchConfig:
    """One tuning job: what `python -m tuning.search` parses its flags into. Units in the comments."""

    scenarios: tuple[int, ...]
    controller: str = "bsmc"
    trials: int = 200  # new trials this job runs (0: export the current best only)
    total: int | None = None  # instead of trials: run until the study holds this many trials
    timeout: float | None = None  # s
    sampler: str | None = None  # tpe (nsga2 with multi_objective)
    cost: str = "ise"
    effort_weight: float = 0.0
    max_torque: float | None = None  # N m, replaces the peak requirement
    requirements: tuple[Requirement, ...] = ()
    multi_objective: bool = False
    storage: str = DEFAULT_STORAGE
    study: str | None = None  # default derived from the objective
    export: str | None = None  # default runs/<study>.yaml
    summary: bool = True  # replay baseline and best for the verdict table
    robust: int = 0
    robust_cvar: float | None = None
    workers: int = 1
    heartbeat: float = 2.0  # s
    grace: float = 10.0  # s
    formulation: str = "ode"
    trajectory: str = "figure8"
    start: str = "home"
    disturbance: str = "scenario"
    seed: int | None = None
    disturbance_scale: float = 1.0
    drive: dict = field(default_factory=dict)
    progress: bool = True  # a progress bar on stderr
    refine: int = 0  # --refine: IPOPT from the best N feasible trials after the search (0: off; tuning/refine.py)
    refine_time: float | None = None  # s, the refinement's budget (None: as long as the search's trials took)
    duration: float = 10.0  # s, the horizon of every run
    # the problem's own seeds (None: `seed`, else 0); `seed` itself is the sampler's
    disturbance_seed: int | None = None
    robust_seed: int | None = None
    given: Problem | None = None  # the Problem itself (a command parsed it): wins over the fields above

    def validate(self) -> None:
        """Everything that can be checked before anything is created; ValueError names the flag."""
        if self.trials < 0:
            raise InputError(f"--trials: expected 0 or more, got {self.trials}")
        if self.total is not None and self.total < 0:
            raise InputError(f"--total: expected 0 or more, got {self.total}")
        if self.workers < 1:
            raise InputError(f"--workers: expected at least 1, got {self.workers}")
        if not (self.heartbeat > 0 and self.grace > self.heartbeat):
            raise InputError(f"--heartbeat/--grace: expected 0 < heartbeat < grace, got {self.heartbeat}, "
                             f"{self.grace}")
        if self.timeout is not None and not self.timeout > 0:
            raise InputError(f"--timeout: expected a positive number of seconds, got {self.timeout}")
        check_sampler(self.sampler_name, self.multi_objective)
        if self.multi_objective and len(set(self.scenarios)) < 2:
            raise InputError("--multi-objective: needs two or more scenarios, one objective each")
        check_refine(self.refine, self.scenarios, self.multi_objective, self.robust, self.drive,  # --refine
                     self.refine_time, self.timeout)
        check_storage(self.storage)
        self.problem()  # every field of what a trial scores

    @property
    def sampler_name(self) -> str:
        return sampler_name(self.sampler, self.multi_objective)

    def problem(self) -> Problem:
        """What a trial scores (tuning/problem.py): the one place the config, the name and the export come from."""
        if self.given is not None:
            return self.given
        seed = self.seed or 0
        try:
            return Problem(
                controller=self.controller, scenarios=tuple(self.scenarios), cost=self.cost,
                effort_weight=self.effort_weight, multi_objective=self.multi_objective,
                requirements=tuple(self.requirements), max_torque=self.max_torque, trajectory=self.trajectory,
                start=self.start, duration=self.duration, disturbance=self.disturbance,
                disturbance_scale=self.disturbance_scale,
                disturbance_seed=seed if self.disturbance_seed is None else self.disturbance_seed,
                formulation=self.formulation, drive=dict(self.drive), robust=self.robust,
                robust_cvar=self.robust_cvar, robust_seed=seed if self.robust_seed is None else self.robust_seed)
        except ProblemError as exc:  # this config speaks the command line
            raise InputError(f"{flag_of(Problem, exc.field)}: {exc.detail}") from None

    def objective(self) -> Objective:
        return self.problem().objective()


def sampler_name(sampler: str | None, multi_objective: bool) -> str:
    return sampler or ("nsga2" if multi_objective else "tpe")


def check_sampler(name: str, multi_objective: bool) -> None:
    if multi_objective and name not in MULTI_OBJECTIVE:
        raise InputError(f"--multi-objective: sampler {name!r} is single-objective only "
                         f"(use one of {', '.join(MULTI_OBJECTIVE)})")


def replay_violates(rows: list[dict] | None) -> bool:
    """The 1 ms verdict replay found a requirement violated (no rows: it did not run)."""
    return any(r["verdict"] == "violated" for r in rows or [])


@dataclass
class SearchResult:
    """What a search found. best: the best feasible trial (None: none meets the requirements; then
    `least_violating` is the closest one, exported under a name that says so)."""

    study: optuna.Study
    objective: Objective
    best: optuna.trial.FrozenTrial | None
    least_violating: optuna.trial.FrozenTrial | None
    export_path: Path | None
    verdict: list[dict] | None  # the verdict rows (SI units) of the exported trial, None without summary
    interrupted: bool
    aborted: bool
    wall: float  # s, the trials of this run
    n_run: int  # trials this run asked for
    config: SearchConfig | None = None
    refine_wall: float = 0.0  # s, --refine after the trials (building its model included)
    refine_budget: float | None = None  # s, what --refine was given

    @property
    def feasible(self) -> bool:
        return self.best is not None

    @property
    def exported(self) -> optuna.trial.FrozenTrial | None:
        return self.best or self.least_violating

    @property
    def replay_disagrees(self) -> bool:
        """The tuner found the best feasible, but the 1 ms replay of the verdict finds a violation."""
        return self.best is not None and replay_violates(self.verdict)

    @property
    def returncode(self) -> int:
        return 0 if (self.feasible and not self.replay_disagrees and not self.interrupted) else 1

    def table(self) -> pd.DataFrame | None:
        if self.verdict is None or self.exported is None:
            return None
        return verdict_table(self.verdict, f"trial {self.exported.number}")


def _open_or_create(cfg: SearchConfig, obj: Objective, name: str) -> tuple[optuna.Study, int]:
    """The study and the trials it held before this command; a new one gets its baseline trial and config.

    Safe for two commands starting on one new study at once. Creating a name is the one atomic step both
    storages give (the journal: the first CREATE_STUDY record in the file wins; an RDB: the unique study
    name), so only the command whose create_study succeeds enqueues the baseline; the other gets
    DuplicatedStudyError and loads the study. The creator records the config after the baseline: a study
    with its config has its baseline, and one without a config holding at most one WAITING trial may be
    being created this instant, so it gets --grace s to record its config before the check (a study from
    elsewhere, which has none, is then taken unchecked, as it always was)."""
    storage = open_storage(cfg.storage)
    cc = cfg.problem().config()
    baseline = gains_to_params(cfg.controller, obj.default_gains)
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        directions = ["minimize"] * (len(obj.scenarios) if cfg.multi_objective else 1)
        try:
            study = optuna.create_study(study_name=name, storage=storage, directions=directions)
        except optuna.exceptions.DuplicatedStudyError:  # another command created it after our load_study
            study = optuna.load_study(study_name=name, storage=storage)
        else:
            study.enqueue_trial(baseline, user_attrs={"baseline": True})
            study.set_user_attr("config", cc)
            study.set_user_attr("sampler", cfg.sampler_name)
            return study, 0
    deadline, pause = time.monotonic() + cfg.grace, 0.01
    while (old := study.user_attrs.get("config")) is None and time.monotonic() < deadline:
        ts = study.get_trials(deepcopy=False)
        if len(ts) > 1 or any(t.state != TrialState.WAITING for t in ts):
            break  # trials have run: not a study being created
        time.sleep(pause)  # polls the storage, which has no notification
        pause = min(2 * pause, 0.2)
    if old is not None and old != cc:
        diff = ", ".join(f"{k}: {old.get(k)!r} -> {v!r}" for k, v in cc.items() if old.get(k) != v)
        raise InputError(f"--study: {name!r} was created for another objective ({diff}); choose another --study")
    n_existing = len(study.get_trials(deepcopy=False))
    study.set_user_attr("sampler", cfg.sampler_name)
    if n_existing == 0:  # a study made elsewhere, or whose creator died before its baseline
        study.enqueue_trial(baseline, user_attrs={"baseline": True})
    return study, n_existing


def run_search(cfg: SearchConfig, log: Callable[[str], None] = print, restore_signals: bool = True) -> SearchResult:
    """Run the job: create or continue the study, run the trials, export the best feasible gains
    (or the least violating under `<export>.infeasible.yaml`), and replay them for the verdict.
    SIGINT/SIGTERM stop it gracefully; their handlers are restored on return unless restore_signals
    is False (the CLI keeps them, so that a late Ctrl-C while the process ends changes nothing)."""
    cfg.validate()
    obj = cfg.objective()
    name = cfg.study or cfg.problem().study_name()
    export_path = Path(cfg.export) if cfg.export else Path("runs") / f"{name}.yaml"
    check_output_file(export_path, "--export")  # before any trial: a run must not end on an unwritable path
    check_output_file(infeasible_path(export_path), "--export")

    optuna.logging.set_verbosity(optuna.logging.ERROR)  # failures are counted and kept in user attrs
    if cfg.trials == 0 and cfg.total is None:  # export only: the study must exist; create nothing
        path = storage_path(cfg.storage)
        if (path is not None and not path.exists()) or name not in study_names(open_storage(cfg.storage,
                                                                                               create=False)):
            raise InputError(f"--trials 0: no study {name!r} in {cfg.storage} to export from")
    study, n_existing = _open_or_create(cfg, obj, name)
    n_run = cfg.trials if cfg.total is None else max(0, cfg.total - n_existing)
    spec = RunSpec(cfg.storage, name, obj, cfg.sampler_name, cfg.seed, n_existing, cfg.multi_objective,
                   run_id=uuid.uuid4().hex[:12], heartbeat=cfg.heartbeat, grace=cfg.grace,
                   n_params=3 * len(SPACES[cfg.controller]))
    study, storage = open_study(spec)  # with its heartbeat settings and the worker-0 sampler
    reap_stale(study, storage, spec.grace)
    aware = "uses" if cfg.sampler_name in CONSTRAINT_AWARE else "ignores"
    log(f"study {name!r} in {cfg.storage}: {n_existing} trials so far; running {n_run} more with "
        f"{cfg.sampler_name} ({aware} the requirements as constraints)"
        + (f" on {cfg.workers} worker processes" if cfg.workers > 1 else ""))

    stop = GracefulStop(restore=restore_signals)
    with stop:  # held to the end, so that a late Ctrl-C cannot interrupt the export
        obj.baseline()  # the requirements, once, before the clock starts (the workers inherit them)
        tqdm.monitor_interval = 0  # no monitor thread: workers fork only while no other thread runs
        bar = tqdm(total=n_run, file=sys.stderr, unit="trial", mininterval=0.5, dynamic_ncols=True,
                   disable=not cfg.progress or n_run == 0)

        def progress(n: int = 1) -> None:
            """Advance the bar; its 'best' follows every feasible improvement (the summary's rule: the least
            value, or sum of values, of a complete feasible trial)."""
            done = [(sum(t.values), t.number) for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                    if feasible(t)]  # references, no copies
            if done:
                v, num = min(done)
                bar.set_postfix_str(f"best feasible {v:.5g} (trial {num})", refresh=False)
            bar.update(n)

        t0 = time.perf_counter()
        search_timeout = search_time_limit(cfg)
        deadline = time.time() + search_timeout if search_timeout else float("inf")
        used = [0]

        def claim() -> bool:
            if used[0] >= n_run or time.time() > deadline:
                return False
            used[0] += 1
            return True

        interrupted = False
        if n_run and cfg.workers > 1:
            interrupted = run_parallel(spec, n_run, cfg.workers, search_timeout, stop, progress)
            reap_stale(study, storage, spec.grace, run_id=spec.run_id)  # the workers are gone
            missing = n_run - trials_of_run(study, spec.run_id)
            if missing > 0 and not interrupted and time.time() < deadline:
                used[0] = n_run - missing  # slots a dead worker claimed but never used
                interrupted = run_trials(study, storage, spec, claim, stop, progress)
        elif n_run:
            interrupted = run_trials(study, storage, spec, claim, stop, progress)
        reap_stale(study, storage, spec.grace, run_id=spec.run_id)
        bar.close()
        wall = time.perf_counter() - t0
        interrupted = interrupted or stop.requested
        # --refine: after the search, before the best is chosen, so that the export picks a better refined trial
        refine_wall, budget = 0.0, None
        if cfg.refine and not interrupted and not stop.aborted:
            budget, limit = refine_budget(cfg, study, wall if n_run else None)
            t_refine = time.perf_counter()
            refine_search(study, storage, spec, stop, cfg.refine, log, budget, limit)
            refine_wall = time.perf_counter() - t_refine
            interrupted = interrupted or stop.requested
        # --refine end

        best = best_trial(study, cfg.multi_objective)
        record_best(study, best)
        closest = None if best is not None else least_violating(study)
        chosen = best or closest
        rows = None
        path = None
        if chosen is not None:
            gains = params_to_gains(cfg.controller, chosen.params)
            if cfg.summary and not stop.aborted:
                try:
                    with stop.simulating():  # a Ctrl-C here skips the table
                        rows = verdict_rows(obj, gains, f"trial {chosen.number}")
                except KeyboardInterrupt:
                    log("verdict table skipped (interrupted)")
                    interrupted = True
                except SimulationError as exc:
                    log(f"verdict table skipped: the replay failed ({exc})")
            # the replay decides too: gains the 1 ms replay finds violating never take the asked name
            meets = best is not None and not replay_violates(rows)
            path = export_path if meets else infeasible_path(export_path)
            export(path, study, chosen, cfg.problem(), cfg.storage,
                   requirements=plain(rows, f"trial {chosen.number}") if rows else tuner_rows(obj, chosen),
                   feasible=meets)
        return SearchResult(study, obj, best, closest, path, rows, interrupted, stop.aborted, wall, n_run, cfg,
                            refine_wall, budget)


def search_time_limit(cfg: SearchConfig) -> float | None:
    """The search's trials' share of --timeout in s: all of it, or with --refine what --refine-time leaves (by
    default half), so that the command ends by --timeout."""
    if not cfg.timeout or not cfg.refine:
        return cfg.timeout
    return cfg.timeout - cfg.refine_time if cfg.refine_time is not None else cfg.timeout / 2


def refine_budget(cfg: SearchConfig, study: optuna.Study, search_wall: float | None) -> tuple[float, str]:
    """--refine's wall time in s, and the flag that set it: --refine-time, else as long as the search's trials
    took in this run (with --trials 0, the summed durations of the study's own trials: evaluation time, which
    with several workers exceeds their wall time), and never past --timeout."""
    limit = "--refine-time"
    if cfg.refine_time is not None:
        budget = cfg.refine_time
    elif search_wall is not None:
        budget = search_wall
    else:
        budget = sum(trial_seconds(t) for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                     if t.user_attrs.get("source") != "refine")
    left = cfg.timeout - (search_wall or 0.0) if cfg.timeout else math.inf
    if left < budget:
        budget, limit = left, "--timeout"
    return max(budget, 0.0), limit


def infeasible_path(path: Path) -> Path:
    """runs/x.yaml -> runs/x.infeasible.yaml: gains that meet no requirement set never take the asked name."""
    return path.with_name(path.stem + ".infeasible" + (path.suffix or ".yaml"))


def tuner_rows(obj: Objective, t: optuna.trial.FrozenTrial) -> list[dict]:
    """Without a replay: the requirements with the values the tuner itself read in the trial."""
    rows = []
    for s in obj.scenarios:
        bnd = obj.bounds(s)
        for metric, values in (("conv", t.user_attrs.get(f"conv_s{s}")), ("rms", t.user_attrs.get(f"rms_s{s}"))):
            for j in range(3):
                lim = float(bnd[metric][j])
                if math.isfinite(lim) and values is not None:
                    rows.append({"scenario": int(s), "metric": metric, "joint": j + 1, "value": values[j],
                                 "bound": lim, "source": "tuner"})
    return rows


def parse_requirements(texts: list[str], files: list[str]) -> tuple[Requirement, ...]:
    reqs = [r for f in files for r in load_requirements(f)]
    return tuple(reqs + [parse_requirement(t) for t in texts])


def add_requirement_options(ap: ArgumentParser) -> None:
    g = ap.add_argument_group("requirements (per joint and scenario; default: no worse than the default gains)")
    g.add_argument("--require", action="append", default=[], metavar="REQ",
                   help=f"a requirement, repeatable; metrics conv [s], rms [rad], peak [N m], chatter [N m/s] "
                        f"({EXAMPLE})")
    g.add_argument("--requirements", action="append", default=[], metavar="FILE.yaml",
                   help="a YAML file 'require: [rms<=0.2mrad, ...]', repeatable")


def build_parser(problem_cls: type[Problem] = Problem) -> ArgumentParser:
    """The run options, then every field of `problem_cls` (tuning/problem.py) as its options."""
    ap = ArgumentParser(prog="python -m tuning.search", description=__doc__.splitlines()[0])
    n = ap.add_mutually_exclusive_group()
    n.add_argument("--trials", type=int, default=200, metavar="N",
                   help="new trials this command runs, in total (0: export only; --refine adds its own trials)")
    n.add_argument("--total", type=int, default=None, metavar="N",
                   help="run until the study holds N trials in total (finishes an interrupted job)")
    ap.add_argument("--timeout", type=float, default=None, metavar="S",
                    help="stop after this many seconds (default: no limit): the search's trials, and a --refine "
                         "after them (the search then gets what --refine-time leaves, by default half)")
    ap.add_argument("--sampler", choices=SAMPLERS, default=None,
                    help="Optuna sampler (default tpe; nsga2 with --multi-objective)")
    ap.add_argument("--seed", type=int, default=None,
                    help="seed of the sampler, and of the random disturbance and the robust draws unless "
                         "--disturbance-seed or --robust-seed says otherwise (default: none, and 0 for those two)")
    ap.add_argument("--storage", default=DEFAULT_STORAGE, metavar="URL",
                    help="Optuna storage: journal:PATH (a journal file, safe for several processes on one host), "
                         "sqlite:///PATH or postgresql://... (several hosts)")
    ap.add_argument("--study", default=None, metavar="NAME", help="study name (default derived, e.g. bsmc-s2-ise)")
    ap.add_argument("--export", default=None, metavar="PATH.yaml",
                    help="gains YAML to write (default runs/<study>.yaml; <name>.infeasible.yaml when no trial "
                         "meets the requirements)")
    ap.add_argument("--no-summary", action="store_true", help="skip the baseline-against-best replay table")
    ap.add_argument("--workers", type=int, default=1, metavar="N",
                    help="worker processes on this machine (each its own integrator)")
    ap.add_argument("--heartbeat", type=float, default=2.0, metavar="S", help="seconds between worker heartbeats")
    ap.add_argument("--grace", type=float, default=10.0, metavar="S",
                    help="seconds without a heartbeat before a RUNNING trial counts as dead and is marked FAIL")
    ap.add_argument("--refine", nargs="?", const=1, default=0, type=int, metavar="N",
                    help="after the search, refine the best N feasible trials with IPOPT on smooth forms of the cost "
                         "and requirements, each refined point a trial of the study (N = 1 without a number; "
                         "0: off; scenarios 1 and 2 only; docs/refine.md)")
    ap.add_argument("--refine-time", type=float, default=None, metavar="S",
                    help="wall-time budget of --refine in seconds, building its model included (default: as long "
                         "as the search's trials took in this run; with --trials 0, the study's trials' durations; "
                         "never past --timeout; below 10 s nothing is refined)")
    add_problem_options(ap, problem_cls)
    return ap


def config_from_args(a, problem_cls: type[Problem] = Problem) -> SearchConfig:
    check_sampler(sampler_name(a.sampler, a.multi_objective), a.multi_objective)  # the first thing it says
    p = problem_from_args(a, problem_cls)
    return SearchConfig(
        scenarios=p.scenarios, controller=p.controller, trials=a.trials, total=a.total, timeout=a.timeout,
        sampler=a.sampler, cost=p.cost, effort_weight=p.effort_weight, max_torque=p.max_torque,
        requirements=p.requirements, multi_objective=p.multi_objective, storage=a.storage, study=a.study,
        export=a.export, summary=not a.no_summary, robust=p.robust, robust_cvar=p.robust_cvar, workers=a.workers,
        heartbeat=a.heartbeat, grace=a.grace, formulation=p.formulation, trajectory=p.trajectory, start=p.start,
        disturbance=p.disturbance, seed=a.seed, disturbance_scale=p.disturbance_scale, drive=dict(p.drive),
        refine=a.refine, refine_time=a.refine_time, duration=p.duration, disturbance_seed=p.disturbance_seed,
        robust_seed=p.robust_seed, given=p,
    )


def report(res: SearchResult) -> None:
    """Counts, Pareto front, the verdict table and where the gains went."""
    obj, study = res.objective, res.study
    if res.aborted:
        print("aborted: the running trial was marked FAIL", file=sys.stderr)
    elif res.interrupted:
        print("stopped on request after the running trial", file=sys.stderr)
    c = counts(study)
    print(f"trials: {c['complete']} complete, {c['fail']} failed, {c['pruned']} pruned "
          f"({len(study.trials)} in the study; this run {res.wall:.1f} s"
          + (f", --refine {res.refine_wall:.1f} s of {res.refine_budget:.1f} s" if res.refine_budget is not None
             else "") + ")")
    if res.exported is None:
        print("no complete trial yet: nothing exported")
        return
    if res.best is not None and len(obj.scenarios) > 1 and len(study.directions) > 1:
        print("Pareto front (feasible):")
        print(format_table(pd.DataFrame(
            [{"trial": t.number, **{f"value_s{s}": v for s, v in zip(obj.scenarios, t.values, strict=True)}}
             for t in pareto_front(study)])))
    table = res.table()
    if table is not None:
        ran = ", ".join(dict.fromkeys(obj.loop(obj.scenario(s)).settings.label for s in obj.scenarios))
        print(f"verdict: trial {res.exported.number} against the baseline (default gains), 1 ms replay, {ran}")
        print(format_table(table))
    if res.best is None:
        t = res.least_violating
        named = named_constraints(t)
        seen = [r for r in (res.verdict or []) if r["verdict"] == "violated"]
        if seen:
            what = "; ".join(f"{r['metric']} of joint {r['joint']} in scenario {r['scenario']}: "
                             f"{r[f'trial {t.number}']:.4g} > {r['bound']:.4g} {r['unit']}" for r in seen[:4])
        else:
            what = violations_text(named) + " (the tuner's own check, with its margin)"
        print(f"no trial meets the requirements. The least violating is trial {t.number}: {what}.")
        print(f"its gains: {res.export_path} (not exported as tuned gains)")
        return
    if res.replay_disagrees:
        bad = [f"{r['metric']} of joint {r['joint']} in scenario {r['scenario']}" for r in res.verdict
               if r["verdict"] == "violated"]
        print(f"the tuner's best (trial {res.best.number}) violates in the 1 ms replay: {'; '.join(bad)}; "
              f"its gains: {res.export_path} (not exported as tuned gains)")
        return
    if res.best.user_attrs.get("baseline"):
        print("note: no trial beat the default gains: the exported gains are the baseline itself")
    print(f"best feasible value {sum(res.best.values):.6g} (trial {res.best.number}); gains: {res.export_path}")
    print("open the study in Optuna's own clients: " + "; ".join(client_commands(res.config.storage,
                                                                                 study.study_name)))


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    res = run_search(config_from_args(a), restore_signals=False)
    report(res)
    return res.returncode


if __name__ == "__main__":
    rc = run_cli(main)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C while the interpreter shuts down changes nothing
    sys.exit(rc)
