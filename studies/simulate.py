"""`python -m studies.simulate`: one closed-loop run, its metrics table, CSV and plot."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import pandas as pd

from controllers import get_controller
from controllers import simulate as run_loop
from controllers.closed_loop import DEFAULT_OPTIONS
from controllers.results import SimResult, shown_metrics
from model import DeltaParams, DeltaRobot
from model.dae import FORMULATIONS
from model.errors import InputError, check_horizon
from model.motion import PickCycle
from model.params import write_text_atomic
from model.scenarios import get_scenario
from model.trajectories import DEFAULT_TRAJECTORY, check_path, make_reference, trajectory_config
from tuning.cli import (
    REQUIREMENTS_GROUP,
    ArgumentParser,
    add_requirement_options,
    add_run_options,
    controller_arg,
    drive_overrides,
    parse_requirements,
    parse_scenario,
    replay_path,
    run_cli,
)
from tuning.gains_io import GainsFile, GainsFileError, load_gains
from tuning.objective import Objective
from tuning.paths import check_output_file
from tuning.requirements import PICK_ONLY, Requirement, RequirementError, parse_requirement
from tuning.tables import format_table
from tuning.verdict import verdict_rows, verdict_table


def format_metrics(df: pd.DataFrame) -> str:
    """A metrics table a person can read: units in the headers, errors in mrad; NaN (a joint that
    never converges) prints as 'never'."""
    return format_table(shown_metrics(df))


def simulate(
    controller: str,
    scenario: int,
    gains_path: str | None = None,
    params: DeltaParams | None = None,
    trajectory: str = DEFAULT_TRAJECTORY,
    start: str = "home",
    disturbance: str = "scenario",
    seed: int | None = None,
    disturbance_scale: float = 1.0,
    duration: float = 10.0,
    dt: float = 1e-3,
    formulation: str | None = None,
    drive: dict | None = None,
    plant: DeltaParams | None = None,
) -> SimResult:
    """The run `python -m studies.simulate` makes, for other commands and tests to reuse: the command's
    conditions turned into a scenario and loop settings, then one `controllers.simulate` run.

    Parameters
    ----------
    controller : str
        A name of `controllers.CONTROLLERS`.
    scenario : int
        1-4 (model/scenarios.py).
    gains_path : str, optional
        A gains YAML (as `tuning.search` exports it) for this controller; the defaults when None.
    params : DeltaParams, optional
        The plant (the paper's when None).
    trajectory, start : str
        The reference path and the start pose, as the command's --trajectory and --start.
    disturbance, seed, disturbance_scale
        The scenario's disturbance replaced ('scenario': kept), its seed, and its amplitude factor.
    duration, dt : float
        s, the horizon and the output step.
    formulation : str, optional
        The plant model (the scenario's when None).
    drive : dict, optional
        Drive fields that replace the scenario's (as `tuning.cli.drive_overrides` returns them).
    plant : DeltaParams, optional
        The plant when it is not `params`, the controller's model (a replay of gains on a true robot).

    Returns
    -------
    SimResult
        With the solver's warnings collected (`warnings`), unless the scenario sets its own integrator options.

    Raises
    ------
    InputError
        An unknown controller or scenario, a bad horizon (the message names the flag), or a reference the
        robot cannot reach.
    GainsFileError
        A gains file that cannot be read or holds another controller's gains.
    SimulationError
        The integrator failed.
    """
    get_controller(controller)
    check_horizon(duration, dt, prefix="--")
    gains = None
    if gains_path is not None:
        gains = load_gains(gains_path, controller=controller).gains
    params = params or DeltaParams()
    nominal = None
    if plant is not None and plant != params:
        params, nominal = plant, params
    sc = get_scenario(scenario, disturbance, seed=seed or 0, scale=disturbance_scale, **(drive or {}))
    settings = sc.settings.replace(formulation=formulation, trajectory=trajectory)
    robot = DeltaRobot(params)
    make_reference(trajectory, robot, settings.soft_start).check_reachable(robot, duration)
    if not isinstance(trajectory, str):
        check_path(trajectory, robot, duration)
    if settings.options is None:  # a single run reports what the solver said (tuning keeps it quiet)
        settings = settings.replace(options=dataclasses.replace(DEFAULT_OPTIONS, warnings=True))
    return run_loop(controller, gains, sc, duration=duration, dt=dt, start=start, params=params, nominal=nominal,
                    settings=settings)


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.simulate", description=__doc__)
    controller_arg(ap, default=None, help_="control law (default: the one in --gains, else bsmc)")
    ap.add_argument("--scenario", type=parse_scenario, default=None,
                    help="1 nominal, 2 disturbed, 3 drive limits, 4 robust (default: the --gains YAML's first "
                         "scenario, else 1)")
    ap.add_argument("--gains", help="gains YAML (as exported by tuning.search); its model, formulation and "
                                    "requirements are the replay's unless a flag says otherwise")
    ap.add_argument("--params", help="plant parameters YAML (DeltaParams, with its joint friction, as "
                                     "studies.identify writes it), also the law's model; default: the --gains "
                                     "YAML's model, else the paper's")
    ap.add_argument("--plant", metavar="FILE.yaml",
                    help="replay on this plant (a DeltaParams YAML) while the law keeps its model (--params, else "
                         "the --gains YAML's, else the paper's): gains tuned on one model, run on the true robot; "
                         "the verdict's baseline is the default gains on the same plant and model")
    add_run_options(ap)
    ap.add_argument("--duration", type=float, default=None,
                    help="horizon [s] (default: the --gains YAML's, else 10)")
    ap.add_argument("--dt", type=float, default=1e-3, help="output step [s]")
    ap.add_argument("--formulation", default=None, choices=sorted(FORMULATIONS),
                    help="plant model (default: the --gains YAML's, else reduced; scenarios 3 and 4 run the ode "
                         "plant with fixed RK4 steps)")
    ap.add_argument("--csv", help="write the time series here")
    ap.add_argument("--plot", help="write a PNG figure here")
    ap.add_argument("--path-plot", metavar="FILE.png",
                    help="write the platform path in x-z here, tracked against the reference (with --gains: the "
                         "default gains' too)")
    add_requirement_options(ap.add_argument_group(REQUIREMENTS_GROUP))
    ap.add_argument("--max-torque", type=float, default=None, metavar="NM",
                    help="peak |tau_cmd| limit of the verdict in N m, replaces the peak requirement (default: the "
                         "--gains YAML's, else the drive's tau_max or 1.002 x the baseline's peak)")
    a = ap.parse_args(argv)
    check_output_file(a.csv, "--csv")
    check_output_file(a.plot, "--plot")
    check_output_file(a.path_plot, "--path-plot")
    gf = None
    if a.gains:
        gf = load_gains(a.gains, controller=a.controller)  # an explicit --controller must match the file
        a.controller = gf.controller
    a.controller = a.controller or "bsmc"
    recorded = gf.tuned if gf is not None else {}
    if a.scenario is None:
        a.scenario = int(recorded["scenarios"][0]) if recorded.get("scenarios") else 1
        if len(recorded.get("scenarios") or []) > 1:
            print(f"note: replaying scenario {a.scenario} of the {', '.join(map(str, recorded['scenarios']))} the "
                  "gains were tuned on (--scenario chooses)", file=sys.stderr)
    if a.duration is None:
        a.duration = float(recorded.get("duration") or 10.0)
    replay_path(a, gf, a.gains)
    rp = replay_conditions(a, gf)
    for r in rp.requirements:
        if r.metric in PICK_ONLY and r.bound is not None and not isinstance(a.trajectory, PickCycle):
            raise InputError(f"--require: {r} needs a place point: the pick cycle (--trajectory pick), not "
                             f"{a.trajectory}")
    plant = DeltaParams.from_yaml(a.plant) if a.plant else None
    if gf is not None:
        note = tuned_conditions_differ(gf.tuned, a, rp.overrides)
        if note:
            print(f"note: {note}", file=sys.stderr)
    # built before the run: bad requirements are refused before anything is written
    obj = verdict_objective(a, rp, plant) if a.gains or rp.requirements or rp.max_torque is not None else None
    res = simulate(
        a.controller, a.scenario, a.gains, rp.params, a.trajectory, a.start, a.disturbance, a.seed,
        a.disturbance_scale, a.duration, a.dt, rp.formulation, drive_overrides(a), plant,
    )
    print(f"{a.controller}, scenario {a.scenario}, start {a.start}, {a.trajectory}, {a.duration:g} s")
    print(format_metrics(res.metrics()))
    if isinstance(a.trajectory, PickCycle):
        m = res.motion()
        w = m.worst()
        settle = "never within the dwell" if math.isnan(w["settle"]) else f"{1e3 * w['settle']:.1f} ms"
        print(f"pick cycle, {len(m.place)} complete cycle(s), the worst: " + (
            "none complete" if not len(m.place) else
            f"settle {settle}, overshoot {1e3 * w['overshoot']:.4g} mm, cart_peak {1e3 * w['cart_peak']:.4g} mm"))
    print(f"solver: {res.meta['formulation']}, {res.message}"
          + (f", {res.nsteps} steps, {res.nfev} right-hand-side evaluations" if res.nsteps is not None else "")
          + f", {len(res.warnings)} solver warnings" + (f" (first: {res.warnings[0]})" if res.warnings else ""))
    if a.csv:
        write_text_atomic(Path(a.csv), res.to_pandas().to_csv(index=False, float_format="%.10g"))
        print(f"csv: {a.csv}")
    if a.plot:
        from .plots import plot_run

        plot_run(res, a.plot)
        print(f"plot: {a.plot}")
    if a.path_plot:
        from .plots import plot_path_xz

        runs = [(Path(a.gains).stem if a.gains else f"{a.controller} default gains", res)]
        if a.gains:  # the default gains on the same conditions, for comparison
            runs.append((f"{a.controller} default gains", simulate(
                a.controller, a.scenario, None, rp.params, a.trajectory, a.start, a.disturbance, a.seed,
                a.disturbance_scale, a.duration, a.dt, rp.formulation, drive_overrides(a), plant)))
        plot_path_xz(runs, a.path_plot, title=f"{a.controller}, scenario {a.scenario}, {a.trajectory}")
        print(f"path plot: {a.path_plot}")
    if obj is not None:
        print(verdict_text(obj, gf.gains if gf is not None else obj.default_gains, res))
    return 0


@dataclasses.dataclass(frozen=True)
class Replay:
    """The plant, formulation and requirements a run replays: the flags', else the --gains YAML's.
    overrides: where a flag replaced what the YAML records, one phrase each (for the note)."""

    params: DeltaParams | None = None
    formulation: str | None = None
    requirements: tuple[Requirement, ...] = ()
    max_torque: float | None = None
    overrides: tuple[str, ...] = ()


def replay_conditions(a, gf: GainsFile | None) -> Replay:
    """A flag given wins over the YAML; a YAML key missing (older files) means the command's default."""
    if a.max_torque is not None and not (math.isfinite(a.max_torque) and a.max_torque > 0):
        raise InputError(f"--max-torque: expected a positive torque in N m, got {a.max_torque!r}")
    params = DeltaParams.from_yaml(a.params) if a.params else None
    stated = bool(a.require or a.requirements)
    reqs = parse_requirements(a.require, a.requirements)
    if gf is None:
        return Replay(params, a.formulation, reqs, a.max_torque)
    tuned, src = gf.tuned, f"{a.gains}: tuned"
    y_reqs = yaml_requirements(tuned, src)
    y_max = tuned.get("max_torque")
    if y_max is not None and (isinstance(y_max, bool) or not isinstance(y_max, (int, float))
                              or not (math.isfinite(y_max) and y_max > 0)):
        raise GainsFileError(f"{src}.max_torque: expected a positive torque in N m or null, got {y_max!r}")
    y_form = tuned.get("formulation")
    if y_form is not None and y_form not in FORMULATIONS:
        raise GainsFileError(f"{src}.formulation: expected one of {', '.join(sorted(FORMULATIONS))}, got {y_form!r}")
    over = []
    if params is not None and gf.model is not None and params != gf.model:
        y_model = gf.model.to_dict()
        changed = [k for k, v in params.to_dict().items() if v != y_model[k]]
        shown = lambda v: ",".join(f"{x:g}" for x in v) if isinstance(v, list) else f"{v:g}"  # noqa: E731
        over.append(f"plant --params {a.params} (tuned: {', '.join(f'{k}={shown(y_model[k])}' for k in changed)})")
    formulation = a.formulation
    sampled = get_scenario(a.scenario, **drive_overrides(a)).settings.sampled
    if formulation is not None:
        if y_form is not None and formulation != y_form:
            over.append(f"formulation {formulation} (tuned: {y_form})")
    elif y_form is not None and sampled and y_form != "ode":  # a sampled loop runs the ode plant only
        over.append(f"formulation ode+rk4 (tuned: {y_form}; a sampled loop runs the ode plant)")
    else:
        formulation = y_form
    if stated:
        if [str(r) for r in reqs] != list(tuned.get("requirements_stated") or []):
            over.append(f"requirements {', '.join(map(str, reqs))} (tuned: "
                        f"{', '.join(tuned.get('requirements_stated') or []) or 'the defaults'})")
    else:  # the YAML's, less those scoped to another scenario (which do not apply to this run)
        reqs = tuple(r for r in y_reqs if r.scenario in (None, a.scenario))
    max_torque = a.max_torque
    if max_torque is None:
        max_torque = None if y_max is None else float(y_max)
    elif max_torque != y_max:
        over.append(f"max torque {max_torque:g} N m (tuned: {'none' if y_max is None else f'{y_max:g} N m'})")
    return Replay(params or gf.model, formulation, reqs, max_torque, tuple(over))


def yaml_requirements(tuned: dict, src: str) -> tuple[Requirement, ...]:
    texts = tuned.get("requirements_stated") or []
    if not isinstance(texts, list):
        raise GainsFileError(f"{src}.requirements_stated: expected a list of requirements, got {texts!r}")
    try:
        return tuple(parse_requirement(t, f"{src}.requirements_stated") for t in texts)
    except RequirementError as exc:  # the message names the field already
        raise GainsFileError(str(exc)) from None


def tuned_conditions_differ(tuned: dict, a, overrides: tuple[str, ...] = ()) -> str | None:
    """One line when the replay's conditions differ from those the YAML says the gains were tuned on;
    overrides: the flags that replaced what the YAML records (Replay.overrides)."""
    diffs = []
    if "scenarios" in tuned and a.scenario not in tuned["scenarios"]:
        diffs.append(f"scenario {a.scenario} (tuned on {', '.join(map(str, tuned['scenarios']))})")
    for key in ("trajectory", "start"):
        if key in tuned and tuned[key] != trajectory_config(getattr(a, key)):
            shown = tuned[key].get("name", tuned[key].get("kind")) if isinstance(tuned[key], dict) else tuned[key]
            diffs.append(f"{key} {getattr(a, key)} (tuned: {shown})")
    tuned_scale = tuned.get("disturbance_scale", 1.0)  # older files: tuned at the scenario's own amplitude
    if tuned and tuned_scale != a.disturbance_scale:
        diffs.append(f"disturbance scale {a.disturbance_scale:g} (tuned: {tuned_scale:g})")
    replayed = getattr(a, "replayed_drive", {})  # the YAML's own, not a flag's
    changed = {k: v for k, v in drive_overrides(a).items() if k not in replayed}
    if changed and tuned:
        rec = getattr(a, "recorded_drive", {})
        diffs.append("drive " + ", ".join(f"{k}={v}" + (f" (tuned: {rec[k]})" if k in rec else "")
                                          for k, v in changed.items()))
    diffs += overrides
    return ("this replay differs from the conditions the gains were tuned on: " + "; ".join(diffs)) if diffs else None


def verdict_objective(a, rp: Replay, plant: DeltaParams | None = None) -> Objective:
    """The tuner's objective on the replay's conditions, as tuning.search builds it for its verdict table."""
    sampled = get_scenario(a.scenario, **drive_overrides(a)).settings.sampled
    return Objective(a.controller, (a.scenario,), trajectory=a.trajectory, start=a.start,
                     disturbance=a.disturbance, seed=a.seed or 0, requirements=rp.requirements,
                     max_torque=rp.max_torque, disturbance_scale=a.disturbance_scale, duration=a.duration,
                     formulation=rp.formulation or ("ode" if sampled else "reduced"), drive=drive_overrides(a),
                     params=plant if plant is not None else rp.params,
                     nominal=(rp.params or DeltaParams()) if plant is not None else None)


def verdict_text(obj: Objective, gains, res: SimResult) -> str:
    """The gains against the default gains and the requirements (defaults: no worse than them), as
    tuning.search's verdict table; one 1 ms replay of each on the same conditions."""
    rows = verdict_rows(obj, gains, "these gains")
    bad = sum(r["verdict"] == "violated" for r in rows)
    head = (f"verdict against the default gains (1 ms replay, {res.meta['formulation']}): "
            + (f"{bad} requirement(s) violated" if bad else "every requirement met"))
    return head + "\n" + format_table(verdict_table(rows, "these gains"))


if __name__ == "__main__":
    sys.exit(run_cli(main))
