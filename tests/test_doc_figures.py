"""The measured figures of docs/controllers.md and docs/model.md, recomputed and compared with the pages.

Each test reads its numbers from the page (the number written there is the claim), computes them with the
library, and allows half a unit in the last written digit ("0.555": 5e-4, "6e3": 500), plus one sample of the
1 ms output grid for times read on that grid. Only figures that take a second or two at most are here; timings
never are (the pages name the command that prints them).
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from controllers import CTCGains, STSMCGains
from model import DeltaRobot
from model.dae import ReducedDAE
from model.disturbances import paper_disturbance
from model.open_loop import SingularPoseError, simulate_open_loop
from model.trajectories import HOME, make_reference

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS_MD = ROOT / "docs" / "controllers.md"
MODEL_MD = ROOT / "docs" / "model.md"
GRID = 1e-3  # s, the output step of the runs the pages quote
BAND = 2e-3  # rad, the convergence band
NUMBER = r"-?\d+(?:\.\d+)?(?:e-?\d+)?"


def prose(path: Path) -> str:
    """The page with its line breaks as spaces, so that a sentence that wraps still matches."""
    return " ".join(path.read_text().split())


def half_unit(number: str) -> float:
    """Half a unit in the last digit written: the rounding a figure on the page carries."""
    mantissa, _, exponent = number.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 0.5 * 10.0 ** (int(exponent or 0) - decimals)


def figures(text: str, pattern: str) -> tuple[np.ndarray, np.ndarray]:
    """The numbers in the groups of the single match of `pattern`, and the rounding of each."""
    hits = list(re.finditer(pattern, text))
    assert len(hits) == 1, f"the page has {len(hits)} matches of {pattern!r}, expected 1"
    numbers = [n for group in hits[0].groups() for n in re.findall(NUMBER, group)]
    assert numbers, f"no number in the match of {pattern!r}"
    return np.array([float(n) for n in numbers]), np.array([half_unit(n) for n in numbers])


def assert_figures(got, written: tuple[np.ndarray, np.ndarray], slack: float = 0.0, what: str = "") -> None:
    want, tol = written
    got = np.asarray(got, float).ravel()
    assert got.shape == want.shape, f"{what}: computed {got.size} numbers, the page writes {want.size}"
    assert np.all(np.abs(got - want) <= tol + slack + 1e-12), f"{what}: computed {got}, the page writes {want}"


@pytest.fixture(scope="module")
def run(loops):
    """run(controller, scenario, duration) -> the default-gains run from home on the 1 ms grid (cached)."""

    @functools.cache
    def get(name: str, scenario: int, duration: float = 10.0):
        return loops[name].run(scenario=scenario, start="home", duration=duration, dt=GRID)

    return get


@pytest.fixture(scope="module")
def reference():
    return make_reference("figure8", DeltaRobot())


# ------------------------------------------------------------------------------------------ docs/controllers.md
TABLE_ROWS = {  # the first cell of a row of the "Gains" table -> the controller
    "PD (gravity compensation)": "pd",
    "backstepping": "bsp",
    "BSMC, eq. (36)": "bsmc",
    "computed torque": "ctc",
    "super-twisting": "stsmc",
}


@pytest.mark.parametrize("label", list(TABLE_ROWS))
def test_convergence_times_of_the_gains_table(label, run):
    rows = [line for line in CONTROLLERS_MD.read_text().splitlines() if line.startswith(f"| {label} |")]
    assert len(rows) == 1, f"docs/controllers.md: {len(rows)} table rows for {label!r}"
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    written = figures(cells[2], rf"^({NUMBER} / {NUMBER} / {NUMBER}) s$")
    conv = run(TABLE_ROWS[label], 1).metrics()["convergence_time"].to_numpy()
    assert_figures(conv, written, slack=GRID, what=label)


def critically_damped_time(e0: float, de0: float, w: float, horizon: float = 1.5, step: float = 1e-5) -> float:
    """When |e(t)| = |(e0 + (e0' + w e0) t) exp(-w t)| last leaves the band (on a fine grid)."""
    t = np.arange(0.0, horizon, step)
    e = (e0 + (de0 + w * e0) * t) * np.exp(-w * t)
    return float(t[np.flatnonzero(np.abs(e) >= BAND)[-1] + 1])


def test_ctc_defaults_from_the_critically_damped_response(reference):
    text = prose(CONTROLLERS_MD)
    th_d, dth_d, _ = (np.asarray(v).ravel() for v in reference.joint(0.0))
    e0, de0 = DeltaRobot().inverse_kinematics(HOME) - th_d, -dth_d
    assert_figures(e0, figures(text, rf"with e0 = \(({NUMBER}, {NUMBER}, {NUMBER})\) rad"), what="e0")
    assert_figures(de0, figures(text, rf"e0' = -theta_d'\(0\) = \(({NUMBER}, {NUMBER}, {NUMBER})\) rad/s"),
                   what="e0'")
    w23 = figures(text, rf"on joints 2 and 3, w = ({NUMBER}) 1/s gives")[0][0]
    times = [critically_damped_time(e0[j], de0[j], w23) for j in (1, 2)]
    assert_figures(times, figures(text, rf"w = {NUMBER} 1/s gives ({NUMBER}) and ({NUMBER}) s"), what="w = 13")
    needed = next(w for w in range(20, 200) if critically_damped_time(e0[0], de0[0], w) <= 0.1)
    assert_figures(needed, figures(text, rf"0\.1 s would need w = ({NUMBER}) 1/s"), what="w for 0.1 s")
    w1 = figures(text, rf"So w = ({NUMBER}) 1/s, which gives")[0][0]
    assert_figures(critically_damped_time(e0[0], de0[0], w1),
                   figures(text, rf"So w = {NUMBER} 1/s, which gives ({NUMBER}) s by the formula"), what="w = 64")
    g = CTCGains()  # the defaults are the w chosen here: Kp = w^2, Kd = 2 w
    np.testing.assert_allclose(np.sqrt(g.kp), (w1, w23, w23), rtol=1e-15)
    np.testing.assert_allclose(g.kd, 2.0 * np.sqrt(g.kp), rtol=1e-15)


def test_initial_torques_of_ctc_and_stsmc(run):
    text = prose(CONTROLLERS_MD)
    for name, where in (("ctc", "The closed loop measures the times of the table above and commands"),
                        ("stsmc", "the closed loop measures the times of the table above and commands")):
        written = figures(text, rf"{where} tau_cmd\(0\) = \(({NUMBER}, {NUMBER}, {NUMBER})\) N m")
        assert_figures(run(name, 1).tau0, written, what=f"{name} tau_cmd(0)")


def test_stsmc_gains_and_the_super_twisting_conditions():
    text = prose(CONTROLLERS_MD)
    L = figures(text, rf"With L = ({NUMBER}) rad/s\^3 on every joint")[0][0]
    g = STSMCGains()
    k1, k2 = np.asarray(g.k1), np.asarray(g.k2)
    assert np.all(k2 == k2[0])  # the page quotes one k2
    levant = np.sqrt(4.0 * L * (k2[0] + L) / (k2[0] - L))  # the smallest k1 of Levant's condition
    assert_figures(levant, figures(text, rf"Levant needs k1 >= ({NUMBER})"), what="Levant")
    k1_quoted, _ = figures(text, rf"Moreno-Osorio k2 > {NUMBER} at k1 = ({NUMBER})")
    assert k1_quoted[0] == np.min(k1)
    moreno = 3.0 * L + 2.0 * L**2 / k1_quoted[0] ** 2
    assert_figures(moreno, figures(text, rf"Moreno-Osorio k2 > ({NUMBER}) at k1"), what="Moreno-Osorio")
    assert np.all(k2 > L) and np.all(k1 >= levant) and np.all(k2 > 3.0 * L + 2.0 * L**2 / k1**2)


def inverse_inertia(reference) -> tuple[ca.Function, ca.Function]:
    """t -> d/dt (Mbar^-1 d) without the step of d1, and t -> Mbar^-1, both along the reference."""
    robot = DeltaRobot()
    t = ca.SX.sym("t")
    th = reference.joint(t)[0]
    mbar = robot.reduced(th, ca.DM.zeros(3), robot.fk(th))[0]
    d = paper_disturbance(t) - ca.vertcat(0.1 * ca.if_else(t >= 2.0, 1.0, 0.0), 0.0, 0.0)
    rate = ca.Function("rate", [t], [ca.jacobian(ca.solve(mbar, d), t)])
    return rate, ca.Function("minv", [t], [ca.inv(mbar)])


def test_stsmc_perturbation_rate_and_step(reference):
    text = prose(CONTROLLERS_MD)
    rate, minv = inverse_inertia(reference)
    ts = np.arange(0.0, 2.0 * np.pi, 1e-3)  # a common period of the reference and the three sinusoids
    peak = np.max(np.abs(np.asarray(rate.map(len(ts))(ts))), axis=1)
    written = figures(text, rf"max \|rho'\| = \(({NUMBER}, {NUMBER}, {NUMBER})\) rad/s\^3 along the figure-eight")
    assert_figures(peak, written, what="max |rho'| along the reference")
    jump = -np.asarray(minv(2.0)) @ np.array([0.1, 0.0, 0.0])
    written = figures(text, rf"about -\(({NUMBER}, {NUMBER}, {NUMBER})\) rad/s\^2 \(Mbar on the reference at t = 2 s\)")
    assert_figures(-jump, written, what="the step's jump")


def test_stsmc_scenario_2_sliding_variable_and_errors(run, reference):
    text = prose(CONTROLLERS_MD)
    res = run("stsmc", 2)
    dth_d = np.asarray(reference.joint.map(len(res.t))(res.t)[1]).T
    s = np.abs(res.dtheta - dth_d + np.asarray(STSMCGains().lam) * res.err)

    def window(a, b):
        return (res.t >= a - 1e-9) & (res.t <= b + 1e-9)

    bound, tol = figures(text, rf"\|s\| stays below about ({NUMBER}) rad/s after 1 s")
    assert np.max(s[res.t >= 1.0 - 1e-9]) <= bound[0] + tol[0]
    assert_figures(np.max(s[window(1.9, 2.5)]), figures(text, rf"\|s\| rises to at most ({NUMBER}) rad/s over"),
                   what="max |s| around the step")
    for a, b, pattern in ((1.9, 2.5, rf"max \|e1\| over \[1\.9, 2\.5\] s is ({NUMBER} / {NUMBER} / {NUMBER}) µrad"),
                          (1.5, 1.9, rf"over \[1\.5, 1\.9\] s \(({NUMBER} / {NUMBER} / {NUMBER}) µrad")):
        peak = 1e6 * np.max(np.abs(res.err[window(a, b)]), axis=0)
        assert_figures(peak, figures(text, pattern), what=f"max |e1| over [{a}, {b}] s")


def test_stsmc_narrower_smoothing_in_scenario_2(run, loops):
    text = prose(CONTROLLERS_MD)
    eps = figures(text, rf"With eps = ({NUMBER}) the scenario-2 RMS errors")[0][0]
    narrow = loops["stsmc"].run(STSMCGains(eps=eps), scenario=2, start="home", dt=GRID)
    ratio = (run("stsmc", 2).metrics()["rms_err_after_1s"].to_numpy()
             / narrow.metrics()["rms_err_after_1s"].to_numpy())
    written = figures(text, rf"RMS errors after 1 s are ({NUMBER}) to ({NUMBER}) times smaller from home")
    assert_figures([ratio.min(), ratio.max()], written, what=f"RMS with eps = 0.01 over eps = {eps}")


# ------------------------------------------------------------------------------------------------ docs/model.md
def test_the_fall_into_the_singular_pose(robot):
    text = prose(MODEL_MD)
    w0, _ = figures(text, rf"with that asymmetric joint velocity, \(({NUMBER}, {NUMBER}, {NUMBER})\) rad/s")
    with pytest.raises(SingularPoseError) as stop:  # the open loop's own options: reltol 1e-8, abstol 1e-10
        simulate_open_loop(ReducedDAE(robot), robot.inverse_kinematics(HOME), w0, 1.0, GRID)
    assert_figures(stop.value.t, figures(text, rf"\(({NUMBER}) s on a 1 ms grid\)"), what="the stop time")
    assert_figures(stop.value.measure, figures(text, rf"on a 1 ms grid\), with cond\(Phi_P\) about ({NUMBER})"),
                   what="cond(Phi_P) there")
