"""`python -m tuning.search`: tune a controller's gains with Optuna and export them to YAML.

Re-running the same command continues the same study. Ctrl-C (or SIGTERM)
stops after the running trial; a second Ctrl-C aborts it. Either way no trial
is left RUNNING and the best gains so far are exported.
"""

from __future__ import annotations

import signal
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
from tqdm import tqdm

from controllers import CONTROLLERS
from controllers.closed_loop import SimulationError
from model.dae import FORMULATIONS

from .cli import ArgumentParser, add_run_options, drive_overrides, parse_scenario, run_cli
from .objective import COSTS, Objective
from .space import SPACES, gains_to_params, params_to_gains
from .storage import DEFAULT_STORAGE, check_storage, open_storage
from .study import (
    CONSTRAINT_AWARE,
    MULTI_OBJECTIVE,
    SAMPLERS,
    GracefulStop,
    best_trial,
    config,
    counts,
    default_study_name,
    export,
    pareto_front,
)
from .tables import format_table
from .workers import RunSpec, open_study, reap_stale, run_parallel, run_trials, trials_of_run


def build_parser() -> ArgumentParser:
    ap = ArgumentParser(prog="python -m tuning.search", description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="bsmc", choices=list(CONTROLLERS), help="controller to tune")
    ap.add_argument("--scenario", type=parse_scenario, nargs="+", required=True,
                    help="one or more of 1 (nominal), 2 (disturbed), 3 (drive limits), 4 (robust)")
    ap.add_argument("--trials", type=int, default=200, help="new trials this command runs, in total")
    ap.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--sampler", choices=SAMPLERS, default=None,
                    help="Optuna sampler (default tpe; nsga2 with --multi-objective)")
    ap.add_argument("--cost", choices=COSTS, default="ise", help="tracking cost on e1")
    ap.add_argument("--effort-weight", type=float, default=0.0,
                    help="weight on control effort, normalised by the baseline's effort")
    ap.add_argument("--max-torque", type=float, default=None,
                    help="absolute peak |tau_cmd| limit in N m (default: the baseline's peak per joint)")
    ap.add_argument("--multi-objective", action="store_true", help="one objective per scenario (Pareto front)")
    ap.add_argument("--storage", default=DEFAULT_STORAGE,
                    help=f"Optuna storage URL (default {DEFAULT_STORAGE}: a journal file safe for several processes)")
    ap.add_argument("--study", default=None, help="study name (default derived, e.g. bsmc-s2-ise)")
    ap.add_argument("--export", default=None, help="gains YAML to write (default runs/<study>.yaml)")
    ap.add_argument("--no-summary", action="store_true", help="skip the baseline-against-best replay table")
    ap.add_argument("--robust", type=int, default=0, metavar="K",
                    help="score each scenario by the mean over K random draws (payload, disturbance phase, noise seed)")
    ap.add_argument("--robust-cvar", type=float, default=None, metavar="ALPHA",
                    help="with --robust: the mean of the worst (1 - ALPHA) share of the draws (CVaR) instead")
    ap.add_argument("--workers", type=int, default=1, help="worker processes on this machine (each its own integrator)")
    ap.add_argument("--heartbeat", type=float, default=2.0, help="seconds between worker heartbeats")
    ap.add_argument("--grace", type=float, default=10.0,
                    help="seconds without a heartbeat before a RUNNING trial counts as dead and is marked FAIL")
    ap.add_argument("--formulation", default="ode", choices=sorted(FORMULATIONS),
                    help="plant model: ode (reduced, p by closed-form FK, CVODES; fastest), reduced, lagrange")
    add_run_options(ap)
    return ap


def summary_table(obj: Objective, gains_by_label: dict) -> pd.DataFrame:
    rows = []
    for label, gains in gains_by_label.items():
        for s, res in obj.replay(gains).items():
            m = res.metrics()
            row = {"gains": label, "scenario": s, obj.cost: res.cost(obj.cost)}
            for j in range(3):
                row[f"conv{j + 1} [s]"] = float(m["convergence_time"].iloc[j])
            for j in range(3):
                row[f"rms{j + 1} [mrad]"] = 1e3 * float(m["rms_err_after_1s"].iloc[j])
            for j in range(3):
                row[f"peak{j + 1} [N m]"] = float(m["peak_tau"].iloc[j])
            rows.append(row)
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    # -------- validate everything before creating anything
    if a.trials < 1:
        raise ValueError(f"--trials: expected at least 1, got {a.trials}")
    if a.workers < 1:
        raise ValueError(f"--workers: expected at least 1, got {a.workers}")
    if not (a.heartbeat > 0 and a.grace > a.heartbeat):
        raise ValueError(f"--heartbeat/--grace: expected 0 < heartbeat < grace, got {a.heartbeat}, {a.grace}")
    if a.timeout is not None and not a.timeout > 0:
        raise ValueError(f"--timeout: expected a positive number of seconds, got {a.timeout}")
    sampler_name = a.sampler or ("nsga2" if a.multi_objective else "tpe")
    if a.multi_objective and sampler_name not in MULTI_OBJECTIVE:
        raise ValueError(f"--multi-objective: sampler {sampler_name!r} is single-objective only "
                         f"(use one of {', '.join(MULTI_OBJECTIVE)})")
    scenarios = tuple(dict.fromkeys(a.scenario))
    if a.multi_objective and len(scenarios) < 2:
        raise ValueError("--multi-objective: needs two or more scenarios, one objective each")
    obj = Objective(
        a.controller, scenarios, a.cost, a.effort_weight, a.trajectory, a.start, a.disturbance,
        seed=a.seed or 0, max_torque=a.max_torque, formulation=a.formulation, drive=drive_overrides(a),
        robust=a.robust, robust_cvar=a.robust_cvar, robust_seed=a.seed or 0,
    )
    study_name = a.study or default_study_name(obj, a.multi_objective)
    export_path = Path(a.export) if a.export else Path("runs") / f"{study_name}.yaml"
    check_storage(a.storage)
    if export_path.is_dir():
        raise ValueError(f"--export: {export_path} is a folder, expected a YAML file path")

    optuna.logging.set_verbosity(optuna.logging.ERROR)  # failures are counted and kept in user attrs
    storage = open_storage(a.storage)
    directions = ["minimize"] * (len(scenarios) if a.multi_objective else 1)
    cfg = config(obj, a.multi_objective)
    try:
        study = optuna.load_study(study_name=study_name, storage=storage)
        old = study.user_attrs.get("config")
        if old is not None and old != cfg:
            diff = ", ".join(f"{k}: {old.get(k)!r} -> {v!r}" for k, v in cfg.items() if old.get(k) != v)
            raise ValueError(f"--study: {study_name!r} was created for another objective ({diff}); "
                             "choose another --study")
    except KeyError:
        study = optuna.create_study(study_name=study_name, storage=storage, directions=directions)
        study.set_user_attr("config", cfg)
    n_existing = len(study.get_trials(deepcopy=False))
    study.set_user_attr("sampler", sampler_name)
    if n_existing == 0:
        study.enqueue_trial(gains_to_params(a.controller, obj.default_gains), user_attrs={"baseline": True})
    spec = RunSpec(a.storage, study_name, obj, sampler_name, a.seed, n_existing, a.multi_objective,
                   run_id=uuid.uuid4().hex[:12], heartbeat=a.heartbeat, grace=a.grace,
                   n_params=3 * len(SPACES[a.controller]))
    study = open_study(spec)  # with its heartbeat settings and the worker-0 sampler
    reap_stale(study, spec.grace)

    print(f"study {study_name!r} in {a.storage}: {n_existing} trials so far; running {a.trials} more with "
          f"{sampler_name} ({'uses' if sampler_name in CONSTRAINT_AWARE else 'ignores'} the torque constraint)"
          + (f" on {a.workers} worker processes" if a.workers > 1 else ""))
    stop = GracefulStop(restore=False)
    bar = None
    last_best = [0.0]

    def progress(n: int = 1) -> None:
        bar.update(n)
        if time.perf_counter() - last_best[0] > 0.5:
            last_best[0] = time.perf_counter()
            best = best_trial(study, a.multi_objective)
            if best is not None:
                bar.set_postfix_str(f"best {sum(best.values):.5g} (trial {best.number})", refresh=False)

    with stop:  # held to the end, so that a late Ctrl-C cannot interrupt the export
        obj.baseline()  # the limits, once, before the clock starts (the workers inherit them)
        bar = tqdm(total=a.trials, file=sys.stderr, unit="trial", mininterval=0.5, dynamic_ncols=True)
        t0 = time.perf_counter()
        deadline = time.time() + a.timeout if a.timeout else float("inf")
        used = [0]

        def claim() -> bool:
            if used[0] >= a.trials or time.time() > deadline:
                return False
            used[0] += 1
            return True

        if a.workers > 1:
            interrupted = run_parallel(spec, a.trials, a.workers, a.timeout, stop, progress)
            reap_stale(study, spec.grace, run_id=spec.run_id)  # the workers are gone
            missing = a.trials - trials_of_run(study, spec.run_id)
            if missing > 0 and not interrupted and time.time() < deadline:
                used[0] = a.trials - missing  # slots a dead worker claimed but never used
                interrupted = run_trials(study, spec, claim, stop, progress)
        else:
            interrupted = run_trials(study, spec, claim, stop, progress)
        reap_stale(study, spec.grace, run_id=spec.run_id)
        bar.close()
        return report(a, obj, study, stop, export_path, time.perf_counter() - t0, interrupted)


def report(a, obj: Objective, study: optuna.Study, stop: GracefulStop, export_path: Path, wall: float,
           interrupted: bool) -> int:
    """Counts, export, Pareto front and the baseline-against-best table."""
    interrupted = interrupted or stop.requested
    if stop.aborted:
        print("aborted: the running trial was marked FAIL", file=sys.stderr)
    elif interrupted:
        print("stopped on request after the running trial", file=sys.stderr)
    c = counts(study)
    print(f"trials: {c['complete']} complete, {c['fail']} failed, {c['pruned']} pruned "
          f"({len(study.trials)} in the study; this run {wall:.1f} s)")
    best = best_trial(study, a.multi_objective)
    if best is None:
        print("no feasible trial yet: nothing exported")
        return 1
    export(export_path, study, best, obj, a.storage)
    if a.multi_objective:
        print("Pareto front (feasible):")
        print(format_table(pd.DataFrame(
            [{"trial": t.number, **{f"value_s{s}": v for s, v in zip(obj.scenarios, t.values, strict=True)}}
             for t in pareto_front(study)])))
    if not (a.no_summary or stop.aborted):
        try:
            with stop.simulating():  # a Ctrl-C here skips the table
                table = summary_table(obj, {"baseline": obj.default_gains, f"best (trial {best.number})":
                                            params_to_gains(a.controller, best.params)})
            print(format_table(table))
            lim = {s: np.round(obj.limit(s), 2).tolist() for s in obj.scenarios}
            print(f"peak-torque limit per joint [N m]: {lim}")
        except (KeyboardInterrupt, SimulationError):
            print("summary table skipped", file=sys.stderr)
            interrupted = True
    print(f"best value {sum(best.values):.6g} (trial {best.number}); gains: {export_path}")
    return 1 if interrupted else 0


if __name__ == "__main__":
    rc = run_cli(main)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C while the interpreter shuts down changes nothing
    sys.exit(rc)
