"""`python -m studies.crosscheck`: the workbench's Delta dynamics against multibody engines nobody here wrote.

The engine models are built from the robot's own description (DeltaParams), not from the workbench's
equations: three arms on hinges, the platform on a translation joint (it cannot rotate), each forearm pair a
massless length constraint |E_i - B_i| = L2 between the elbow B_i and the platform joint E_i, and the masses
lumped as in the model (m_b = m2 / 2 at every B_i and E_i, the arm's centre of mass at L1 / 2).

- Pinocchio (hard constraints): the constraint Jacobian and drift come from Pinocchio's frame Jacobians and
  classical frame accelerations, the mass matrix and bias forces from its rigid-body algorithms, and the KKT
  system from `pinocchio.forwardDynamics`; integrated with SciPy's DOP853 (Baumgarte-stabilised).
- MuJoCo (soft constraints): each forearm a spatial tendon B_i-E_i whose length an equality constraint holds
  at L2, with solref = (2 dt, 0.5), MuJoCo's stiffest safe time constant; RK4 at a fixed dt. Its deviation is
  the constraint's softness (MuJoCo leaves out dJ/dt q' and holds the constraint by a spring-damper whose time
  constant is 2 dt), so it falls as dt^2; the observed order comes from dt and dt / 2.

The runs: open loop, 1 s from home at rest with the gravity torque at home plus sinusoids and the paper's
disturbance; closed loop, BSMC in scenario 2 (paper gains, the paper's disturbance), 1 s from home. The joint
torque (law or open-loop torque, minus the disturbance, as the workbench applies it) is evaluated at every
integrator stage: the engines call it from their right-hand side (Pinocchio) or from mjcb_control at each RK4
stage (MuJoCo); a law held over a step converges at first order only (the `held` rows show it). The sign-check
rows flip the disturbance on the engine side only: the deviation they show is what a wrong sign would cost.
The workbench side is the ode formulation with CVODES at reltol 1e-13, compared on a 1 ms grid; the figures
and how they were reached: docs/crosscheck.md.

Needs the `crosscheck` extra: pip install -e ".[crosscheck]".
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence

import casadi as ca
import numpy as np
import pandas as pd

from model import DeltaParams, DeltaRobot
from model.dae import IntegratorOptions, make_formulation
from model.disturbances import DisturbanceSpec, disturbance
from model.errors import InputError
from model.open_loop import simulate_open_loop
from model.trajectories import HOME
from studies.baselines.mujoco_delta import MJ_DAMPING_RATIO, MJ_IMPEDANCE, MujocoDelta
from studies.baselines.multibody import (
    ENGINES,
    GRID_DT,
    INSTALL_HINT,
    MODULES,
    PACKAGES,
    EngineMissing,
    Run,
    StageTorque,
    available,
    grid_points,
    require,
    steps_per_sample,
)
from studies.baselines.pinocchio_delta import BAUMGARTE, PIN_RTOL, PinocchioDelta

# The engine models and what they share live in studies/baselines/; their names stay importable from here.
__all__ = ["BAUMGARTE", "ENGINES", "GRID_DT", "INSTALL_HINT", "MJ_DAMPING_RATIO", "MJ_IMPEDANCE", "MODULES",
           "PACKAGES", "PIN_RTOL", "WORKBENCH_FORMULATION", "WORKBENCH_OPTIONS", "EngineMissing", "MujocoDelta",
           "PinocchioDelta", "Run", "StageTorque", "available", "closed_loop_run", "crosscheck", "deviation", "main",
           "observed_order", "open_loop_run", "require", "steps_per_sample", "summary"]

# Workbench side: the ode formulation (the reduced model, p by closed-form FK) with CVODES at reltol 1e-13.
# Its own error (against reltol 1e-14) is 3e-12 rad in the open-loop run, 5e-13 rad in the closed loop; the
# reduced DAE with IDAS reaches 2e-11 and 3e-12 at reltol 1e-12 (IDAS fails to start at 1e-13), 1.5e-9 and
# 1.8e-10 at reltol 1e-10.
WORKBENCH_FORMULATION = "ode"
WORKBENCH_OPTIONS = IntegratorOptions(reltol=1e-13, abstol=1e-15, max_num_steps=1_000_000, jit=False)

# The open-loop input: the gravity torque that holds home, plus these sinusoids (N m, rad/s), plus the
# paper's disturbance. It swings the arms by up to 0.5 rad in 1 s and stays far from singular poses.
OPEN_LOOP_AMPLITUDE = (0.6, -0.4, 0.3)
OPEN_LOOP_FREQUENCY = (3.0, 4.0, 5.0)



def _options_label(formulation: str, options: IntegratorOptions) -> str:
    solver = "CVODES" if formulation == "ode" else "IDAS"
    return f"the workbench's {formulation} formulation, {solver} reltol {options.reltol:g}, abstol {options.abstol:g}"


def open_loop_run(params: DeltaParams | None = None, duration: float = 1.0, formulation: str = WORKBENCH_FORMULATION,
                  options: IntegratorOptions = WORKBENCH_OPTIONS) -> Run:
    """From home at rest: tau(t) = gbar(home) + a sin(w t) with the paper's disturbance."""
    robot = DeltaRobot(params or DeltaParams())
    grid_points(duration)
    theta0, dtheta0 = robot.inverse_kinematics(HOME), np.zeros(3)
    g_home = np.asarray(robot.reduced(theta0, dtheta0, HOME)[2]).ravel()
    t, th, dth = ca.SX.sym("t"), ca.SX.sym("theta", 3), ca.SX.sym("dtheta", 3)
    tau_t = ca.DM(g_home) + ca.DM(OPEN_LOOP_AMPLITUDE) * ca.sin(ca.DM(OPEN_LOOP_FREQUENCY) * t)
    q = DisturbanceSpec("paper").vector()
    tau_fn = ca.Function("tau", [t], [tau_t])
    d_fn = ca.Function("d", [t], [disturbance(t, q)])
    res = simulate_open_loop(make_formulation(formulation, robot), theta0, dtheta0, duration, GRID_DT,
                             tau=tau_fn, d=d_fn, options=options)
    return Run("open loop", float(duration), theta0, dtheta0, ca.Function("tau", [t, th, dth], [tau_t]), d_fn,
               res.theta, _options_label(formulation, options))


def closed_loop_run(params: DeltaParams | None = None, duration: float = 1.0, formulation: str = WORKBENCH_FORMULATION,
                    options: IntegratorOptions = WORKBENCH_OPTIONS) -> Run:
    """BSMC in scenario 2 (paper gains and disturbance), from home at rest."""
    from controllers.closed_loop import ClosedLoop
    from model.scenarios import Drive, LoopSettings, get_scenario

    grid_points(duration)
    scenario = get_scenario(2)
    if scenario.drive != Drive():  # the engine applies tau_cmd - d: no saturation, friction or payload
        raise InputError("scenario 2 has a drive model; the cross-check applies the law's torque as it is")
    loop = ClosedLoop("bsmc", LoopSettings(formulation=formulation, options=options),
                      params=params or DeltaParams())
    res = loop.run(scenario=scenario, start="home", duration=duration, dt=GRID_DT)
    theta0, dtheta0 = loop.start_pose("home")
    k = loop.gains_cls().vector()
    t, th, dth = ca.SX.sym("t"), ca.SX.sym("theta", 3), ca.SX.sym("dtheta", 3)
    q = scenario.disturbance.vector()
    return Run("closed loop BSMC scenario 2", float(duration), theta0, dtheta0,
               ca.Function("law", [t, th, dth], [loop.law.law(t, th, dth, k)]),
               ca.Function("d", [t], [disturbance(t, q)]), res.theta, _options_label(formulation, options))


# ---------------------------------------------------------------------------------------------- the table
def deviation(theta: np.ndarray, run: Run) -> float:
    """max |theta_engine - theta_workbench| over the run and the joints, rad."""
    return float(np.max(np.abs(np.asarray(theta) - run.theta)))


def observed_order(dev_coarse: float, dev_fine: float, ratio: float = 2.0) -> float:
    return math.log(dev_coarse / dev_fine) / math.log(ratio)


def crosscheck(engines: Sequence[str] = ENGINES, duration: float = 1.0, dt: float = 1e-5,
               params: DeltaParams | None = None, formulation: str = WORKBENCH_FORMULATION,
               options: IntegratorOptions = WORKBENCH_OPTIONS, held_dt: float | None = 5e-5,
               sign_check: bool = True, log: Callable[[str], None] | None = None) -> pd.DataFrame:
    """The table: one row per engine, run and step. MuJoCo runs at 2 dt and dt (the order from the pair);
    held_dt: the contrast rows (law held over the step, MuJoCo at 2 held_dt and held_dt; None: none)."""
    for e in engines:
        require(e)
    log = log or (lambda s: None)
    params = params or DeltaParams()
    log(f"workbench runs: {_options_label(formulation, options)}")
    runs = [open_loop_run(params, duration, formulation, options), closed_loop_run(params, duration, formulation,
                                                                                  options)]
    rows = []

    def row(key, engine, kind, label, integrator, step, dev, order=float("nan"), wall=float("nan")):
        rows.append({"key": key, "engine": engine, "constraints": kind, "run": label, "integrator": integrator,
                     "dt [s]": step, "max |dtheta| [rad]": dev, "order": order, "wall [s]": wall})

    names = ("open_loop", "closed_loop")
    if "pinocchio" in engines:
        eng = PinocchioDelta(params)
        for name, run in zip(names, runs):
            log(f"pinocchio: {run.label}")
            th, info = eng.simulate(run)
            row(f"pinocchio_{name}", "pinocchio", "hard", run.label, info["integrator"], "adaptive",
                deviation(th, run), wall=info["wall"])
            if sign_check:
                th, info = eng.simulate(run, sign=-1.0)
                row(f"pinocchio_{name}_sign_flipped", "pinocchio", "hard", f"{run.label}, d flipped (sign check)",
                    info["integrator"], "adaptive", deviation(th, run), wall=info["wall"])
    if "mujoco" in engines:
        cases = [(f"mujoco_{name}", run, False, dt) for name, run in zip(names, runs)]
        if held_dt is not None:
            cases.append(("mujoco_closed_loop_held", runs[1], True, held_dt))
        for key, run, held, h in cases:
            devs = []
            label = f"{run.label}, law held over each step" if held else run.label
            for step in (2.0 * h, h):
                log(f"mujoco: {label}, dt = {step:g} s")
                th, info = MujocoDelta(params, step).simulate(run, held=held)
                devs.append(deviation(th, run))
                order = observed_order(*devs) if len(devs) == 2 else float("nan")
                row(key, "mujoco", "soft", label, "RK4", f"{step:g}", devs[-1], order, info["wall"])
    return pd.DataFrame(rows)


def summary(table: pd.DataFrame) -> list[str]:
    """`name: value` lines: each row key's deviation at its finest step, and MuJoCo's observed orders."""
    out = []
    for _, r in table.groupby("key", sort=False).tail(1).iterrows():
        out.append(f"{r['key']}_max_dev_rad: {r['max |dtheta| [rad]']:.3g}")
        if not math.isnan(r["order"]):
            out.append(f"{r['key']}_order: {r['order']:.2f}")
    return out


def main(argv: list[str] | None = None) -> int:
    from tuning.cli import ArgumentParser
    from tuning.tables import format_table

    ap = ArgumentParser(prog="python -m studies.crosscheck", description=__doc__.splitlines()[0])
    ap.add_argument("--engines", nargs="+", default=list(ENGINES), choices=ENGINES, help="engines to check against")
    ap.add_argument("--duration", type=float, default=1.0, help="s, length of both runs")
    ap.add_argument("--dt", type=float, default=1e-5,
                    help="s, MuJoCo's finest step; it also runs at 2 dt for the observed order")
    ap.add_argument("--held-dt", type=float, default=5e-5,
                    help="s, finest step of the contrast rows with the law held over the step (0: none)")
    ap.add_argument("--formulation", default=WORKBENCH_FORMULATION, choices=("reduced", "lagrange", "ode"),
                    help="the workbench's formulation")
    ap.add_argument("--reltol", type=float, default=WORKBENCH_OPTIONS.reltol, help="the workbench's integrator reltol")
    ap.add_argument("--abstol", type=float, default=WORKBENCH_OPTIONS.abstol, help="the workbench's integrator abstol")
    ap.add_argument("--no-sign-check", action="store_true", help="skip the rows with the disturbance's sign flipped")
    a = ap.parse_args(argv)
    missing = [e for e in a.engines if not available(e)]
    if missing:
        print(f"error: {', '.join(missing)} not installed; install the crosscheck extra: {INSTALL_HINT}",
              file=sys.stderr)
        return 2
    grid_points(a.duration)
    for flag, h in (("--dt", a.dt), ("--held-dt", a.held_dt)):
        if flag == "--held-dt" and h == 0:
            continue
        try:
            steps_per_sample(h), steps_per_sample(2.0 * h)
        except ValueError:
            raise InputError(f"{flag}: the step and twice it must divide {GRID_DT} s, got {h!r}") from None
    options = IntegratorOptions(reltol=a.reltol, abstol=a.abstol, max_num_steps=WORKBENCH_OPTIONS.max_num_steps,
                                jit=False)
    table = crosscheck(a.engines, a.duration, a.dt, formulation=a.formulation, options=options,
                       held_dt=a.held_dt or None, sign_check=not a.no_sign_check,
                       log=lambda s: print(s, file=sys.stderr, flush=True))
    versions = []
    for e in a.engines:
        mod = require(e)
        versions.append(f"{e} {getattr(mod, '__version__', '?')}")
    print(f"against {_options_label(a.formulation, options)}; {', '.join(versions)}; "
          f"max over {a.duration:g} s and the three joints")
    print(format_table(table.drop(columns="key"), nan="-"))
    print()
    for line in summary(table):
        print(line)
    return 0


if __name__ == "__main__":
    from tuning.cli import run_cli

    sys.exit(run_cli(main))
