"""`python -m studies.cycle`: the shortest pick-and-place cycle a controller sustains (docs/motion.md).

A cycle time is feasible when, over `--cycles` complete cycles of the pick cycle in the scenario, the platform
settles to +-0.1 mm of the place point within every dwell and the law commands no more than the scenario's
torque limit (plus any `--require` on the motion metrics or peak). Feasibility need not be monotone in the
cycle time (the scenario's disturbance is periodic and the cycle samples it at other phases), so the search
scans a geometric grid first, then bisects between the shortest feasible grid point and the infeasible one
below it; an infeasible island narrower than the grid step can be missed, and the scan table shows the grid.

It also prints two bounds on the same path, payload and torque limit: TOPP-RA's time-optimal traversal
(the lower bound for any controller; it knows no jerk limit and no disturbance) and the jerk-limited
reference's own shortest period by its inverse dynamics. Their ratios split what the profile loses from
what the controller loses. `--tune K` alternates: tune the gains (K trials, in memory) at a cycle
`--step` shorter than the current shortest, with the motion requirements as constraints, then search again.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from controllers import Gains, get_controller
from controllers.closed_loop import SimulationError, simulate
from model.errors import InputError, RunError
from model.motion import PickCycle
from model.params import DeltaParams
from model.scenarios import get_scenario
from tuning import Problem, tune
from tuning.cli import (
    REQUIREMENTS_GROUP,
    ArgumentParser,
    add_requirement_options,
    controller_arg,
    drive_overrides,
    parse_requirements,
    parse_scenario,
    read_trajectory,
    run_cli,
)
from tuning.gains_io import GainsFile, load_gains, recorded_trajectory
from tuning.paths import check_output_file
from tuning.requirements import MOTION, Requirement
from tuning.tables import format_table

from .cycle_bounds import profile_bound, toppra_bound

CHECKED = (*MOTION, "peak")  # what a cycle's feasibility can require


@dataclass(frozen=True)
class CycleRun:
    """One cycle time tried: feasible or not, the worst cycle's settle (s, NaN never), overshoot and cart_peak (m),
    the peak |tau_cmd| (N m), and the first requirement it failed ('' when feasible)."""

    cycle_time: float
    feasible: bool
    settle: float
    overshoot: float
    cart_peak: float
    peak: float
    failed: str


def horizon(cycle: PickCycle, cycles: int) -> float:
    """s: the lead-in and `cycles` cycles, rounded up to whole ms (a sampled loop runs whole samples)."""
    return math.ceil(1e3 * (cycle.lead_in.duration + cycles * cycle.cycle_time) - 1e-6) / 1e3


def run_cycle(controller: str, gains: Gains | None, cycle: PickCycle, scenario: int, cycles: int = 3,
              requirements: tuple[Requirement, ...] = (), drive: dict | None = None,
              params: DeltaParams | None = None) -> CycleRun:
    """Simulate `cycles` complete pick cycles and check them (module docstring); a failed integration counts
    as infeasible."""
    sc = get_scenario(scenario, **(drive or {}))
    duration = horizon(cycle, cycles)
    settings = sc.settings.replace(formulation="ode", trajectory=cycle)
    try:
        r = simulate(controller, gains, sc, duration=duration, settings=settings, params=params)
    except SimulationError as exc:
        return CycleRun(cycle.cycle_time, False, math.nan, math.nan, math.nan, math.nan, f"the run failed: {exc}")
    w = r.motion().worst()
    peak = float(max(np.max(np.abs(r.tau_cmd)), np.max(np.abs(r.tau0))))
    values = {**w, "peak": peak}
    limits = {"settle": cycle.dwell, "peak": sc.drive.tau_max if sc.drive.tau_max is not None else math.inf,
              "overshoot": math.inf, "cart_peak": math.inf}
    for q in requirements:
        if q.scenario in (None, scenario):
            limits[q.metric] = math.inf if q.bound is None else q.bound
    fails = []
    for m in CHECKED:
        v = values[m]
        if m == "settle" and math.isnan(v):
            fails.append("not settled within the dwell")
        elif v > limits[m] + 1e-12:
            fails.append(f"{m} {v:.4g} > {limits[m]:.4g}")
    failed = "; ".join(fails)
    return CycleRun(cycle.cycle_time, not failed, w["settle"], w["overshoot"], w["cart_peak"], peak, failed)


def shortest_cycle(evaluate, lo: float, hi: float, scan: int = 10, tol: float = 2e-3,
                   progress=None) -> tuple[float | None, list[CycleRun]]:
    """Scan `scan` cycle times geometrically from hi down to lo, then bisect between the shortest feasible one and
    the infeasible grid point below it to `tol` s. Returns the shortest feasible cycle time (None: none on the
    grid) and every run, in the order tried."""
    grid = np.geomspace(hi, lo, scan)
    runs: list[CycleRun] = []

    def ev(tc: float) -> CycleRun:
        r = evaluate(float(tc))
        runs.append(r)
        if progress is not None:
            progress(r)
        return r

    scanned = [ev(tc) for tc in grid]
    feasible = [r for r in scanned if r.feasible]
    if not feasible:
        return None, runs
    best = min(feasible, key=lambda r: r.cycle_time)
    below = [r for r in scanned if r.cycle_time < best.cycle_time]
    if not below:
        return best.cycle_time, runs  # feasible down to the grid's end (lo)
    ok, bad = best.cycle_time, max(r.cycle_time for r in below)
    while ok - bad > tol:
        mid = 0.5 * (ok + bad)
        if ev(mid).feasible:
            ok = mid
        else:
            bad = mid
    return ok, runs


def scan_table(runs: list[CycleRun]) -> pd.DataFrame:
    rows = [{"cycle [s]": f"{r.cycle_time:.4f}", "cycles/min": f"{60 / r.cycle_time:.1f}",
             "feasible": "yes" if r.feasible else "no",
             "settle [ms]": "never" if math.isnan(r.settle) else f"{1e3 * r.settle:.1f}",
             "overshoot [mm]": f"{1e3 * r.overshoot:.4f}", "cart peak [mm]": f"{1e3 * r.cart_peak:.3f}",
             "peak tau_cmd [N m]": f"{r.peak:.2f}", "failed": r.failed or "-"}
            for r in sorted(runs, key=lambda r: -r.cycle_time)]
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.cycle", description=__doc__.splitlines()[0])
    controller_arg(ap, default=None, help_="control law with its default gains (default: the one in --gains, "
                                         "else bsmc)")
    ap.add_argument("--gains", help="gains YAML (as exported by tuning.search); its pick cycle's strokes and dwell "
                                    "are the default")
    ap.add_argument("--scenario", type=parse_scenario, default=3, help="1 nominal, 2 disturbed, 3 drive limits, "
                                                                       "4 robust")
    ap.add_argument("--pick", default=None, metavar="UP,ACROSS,DOWN", help="strokes in mm (default 25,305,25)")
    ap.add_argument("--dwell", type=float, default=None, metavar="S", help="rest at the place and pick points in s "
                                                                           "(default 0.1)")
    ap.add_argument("--cycles", type=int, default=3, help="complete cycles each cycle time must sustain")
    ap.add_argument("--scan", type=int, default=10, help="cycle times of the scan, from --hi down to the TOPP-RA "
                                                         "bound")
    ap.add_argument("--hi", type=float, default=None, metavar="S",
                    help="longest cycle time of the scan in s (default: 2.5 x the reference's own bound)")
    ap.add_argument("--tol", type=float, default=2e-3, metavar="S", help="bisection tolerance in s")
    ap.add_argument("--tune", type=int, default=0, metavar="K",
                    help="tune the gains with K trials per round at a cycle --step shorter than the shortest, while "
                         "that shortens it (0: no tuning)")
    ap.add_argument("--rounds", type=int, default=3, help="at most this many tuning rounds")
    ap.add_argument("--step", type=float, default=0.05, help="with --tune: how much shorter each round aims, as a "
                                                             "fraction")
    ap.add_argument("--seed", type=int, default=0, help="with --tune: the sampler's seed")
    ap.add_argument("--out", default=None, metavar="FILE.yaml", help="with --tune: write the final gains here")
    ap.add_argument("--params", default=None, metavar="FILE.yaml",
                    help="the plant, also the law's model (a DeltaParams YAML with its joint friction; default: the "
                         "--gains YAML's model, else the paper's)")
    add_requirement_options(ap.add_argument_group(REQUIREMENTS_GROUP), note="; default: settle within the dwell, "
                            "peak |tau_cmd| within the scenario's tau_max")
    g = ap.add_argument_group("drive (each overrides the scenario's own value)")
    for name, flag, unit in (("m_load", "--m-load", "kg, plant payload unknown to the controller"),
                             ("tau_max", "--tau-max", "N m, per-joint torque saturation")):
        g.add_argument(flag, dest=f"drive_{name}", type=float, default=None, help=unit)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    for name in ("cycles", "scan"):
        if getattr(a, name) < (1 if name == "cycles" else 2):
            raise InputError(f"--{name}: expected at least {1 if name == 'cycles' else 2}, got {getattr(a, name)}")
    for name in ("tol", "step"):
        v = getattr(a, name)
        if not (math.isfinite(v) and 0 < v < (1 if name == "step" else math.inf)):
            raise InputError(f"--{name}: expected a positive number{' below 1' if name == 'step' else ''}, got {v!r}")
    reqs = parse_requirements(a.require, a.requirements)
    for q in reqs:
        if q.metric not in CHECKED:
            raise InputError(f"--require: {q}: a cycle checks {', '.join(CHECKED)} only")
    check_output_file(a.out, "--out")
    gf: GainsFile | None = None
    if a.gains:
        gf = load_gains(a.gains, controller=a.controller)
        a.controller = gf.controller
    a.controller = a.controller or "bsmc"
    get_controller(a.controller)
    recorded = recorded_trajectory(gf, a.gains or "")
    a.trajectory, a.trajectory_cycle_time = "pick", None
    a.trajectory_pick, a.trajectory_dwell = a.pick, a.dwell
    base = read_trajectory(a)
    if isinstance(recorded, PickCycle):  # the YAML's strokes and dwell, where no flag says otherwise
        base = recorded.replace(**{k: getattr(base, k) for k, flag in (("up", a.pick), ("across", a.pick),
                                                                        ("down", a.pick), ("dwell", a.dwell))
                                   if flag is not None})
    drive = drive_overrides(a)
    sc = get_scenario(a.scenario, **drive)
    if sc.drive.tau_max is None:
        raise InputError(f"--scenario: scenario {a.scenario} has no torque limit; give --tau-max")
    tau_max, m_load = float(sc.drive.tau_max), float(sc.drive.m_load)
    params = DeltaParams.from_yaml(a.params) if a.params else gf.model if gf is not None else None
    plant = params or DeltaParams()
    # the bounds take one coefficient: the smallest joint's, so that they stay lower bounds
    fr = {k: float(np.min(getattr(plant, k))) if getattr(sc.drive, k) is None else float(getattr(sc.drive, k))
          for k in ("viscous", "coulomb")}
    m_load = plant.m_load + m_load  # the file's payload (the law knows it) and the drive's (it does not)
    try:
        bound = toppra_bound(base, params, tau_max, m_load, **fr)
        ref_bound = profile_bound(base, params, tau_max, m_load, **fr)
    except RuntimeError as exc:
        raise RunError(f"bounds: {exc}") from None
    hi = a.hi if a.hi is not None else 2.5 * ref_bound
    if not (math.isfinite(hi) and hi > bound):
        raise InputError(f"--hi: expected a cycle time above the TOPP-RA bound {bound:.4f} s, got {hi!r}")
    gains = gf.gains if gf is not None else None
    label = Path(a.gains).name if a.gains else f"{a.controller} default gains"
    print(f"{a.controller} ({label}), scenario {a.scenario}, pick cycle {1e3 * base.up:g}/{1e3 * base.across:g}/"
          f"{1e3 * base.down:g} mm at z = {base.z:g} m, dwell {base.dwell:g} s, payload {m_load:g} kg, "
          f"tau_max {tau_max:g} N m, {a.cycles} cycle{'s' if a.cycles > 1 else ''} each")

    def progress(r: CycleRun) -> None:
        print(f"  {r.cycle_time:.4f} s: {'feasible' if r.feasible else 'infeasible (' + r.failed + ')'}",
              file=sys.stderr)

    def search(gains) -> tuple[float | None, list[CycleRun]]:
        ev = lambda tc: run_cycle(a.controller, gains, base.replace(cycle_time=tc), a.scenario, a.cycles,  # noqa
                                  reqs, drive, params)
        return shortest_cycle(ev, max(bound, 2 * base.dwell + 1e-3), hi, a.scan, a.tol, progress)

    best, runs = search(gains)
    print("scan, then bisection (cycle times tried):")
    print(format_table(scan_table(runs)))
    if a.tune:
        best, gains = tune_rounds(a, base, gains, best, reqs, drive, search, hi, params)
    if best is None:
        print(f"shortest cycle: none from {hi:.4f} s down to {bound:.4f} s meets the requirements")
    else:
        print(f"shortest cycle: {best:.4f} s ({60 / best:.1f} cycles/min), payload {m_load:g} kg")
    print(f"jerk-limited reference's own shortest period at {tau_max:g} N m (inverse dynamics): {ref_bound:.4f} s "
          f"({60 / ref_bound:.1f} cycles/min)")
    print(f"TOPP-RA time-optimal traversal of the same path, dwells included: {bound:.4f} s "
          f"({60 / bound:.1f} cycles/min)")
    x = math.nan if best is None else best
    print(f"ratios: controller / reference {x / ref_bound:.3f}, reference / TOPP-RA {ref_bound / bound:.3f}")
    print(f"this run {time.perf_counter() - t0:.1f} s")
    print(f"shortest_cycle_s: {x:.6g}")
    print(f"toppra_bound_s: {bound:.6g}")
    print(f"cycle_to_bound: {x / bound:.6g}")
    return 0


def tune_rounds(a, base: PickCycle, gains, best: float | None, reqs, drive, search, hi: float, params=None):
    """--tune: at most --rounds rounds of (tune at (1 - step) x the shortest cycle, search again), kept while the
    shortest cycle shrinks; the final gains are written to --out."""
    tuned_file = None
    for k in range(a.rounds):
        target = best * (1 - a.step) if best is not None else hi  # none feasible yet: start at the scan's top
        req = (Requirement("conv", None), Requirement("rms", None), Requirement("settle", base.dwell), *reqs)
        problem = Problem(controller=a.controller, scenarios=(a.scenario,), params=params,
                          trajectory=base.replace(cycle_time=target),
                          duration=max(horizon(base.replace(cycle_time=target), a.cycles), 1.001), requirements=req,
                          drive=drive)
        res = tune(problem, n_trials=a.tune, seed=a.seed + k)
        if not res.feasible:
            print(f"round {k + 1}: no tuned gains meet the requirements at {target:.4f} s; stopping", file=sys.stderr)
            break
        new_best, runs = search(res.gains)
        print(f"round {k + 1}: tuned at {target:.4f} s ({a.tune} trials); shortest cycle with them "
              f"{'none' if new_best is None else f'{new_best:.4f} s'}")
        if new_best is None or (best is not None and new_best >= best):
            break
        best, gains, tuned_file = new_best, res.gains, res
    if tuned_file is not None and a.out:
        tuned_file.save(a.out)
        print(f"gains: {a.out}")
    return best, gains


if __name__ == "__main__":
    sys.exit(run_cli(main))
