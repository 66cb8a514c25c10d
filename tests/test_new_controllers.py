"""Computed torque (controllers/ctc.py), super-twisting (controllers/stsmc.py) and the controller
states the latter brought: an optional `n_state`, integrated with the plant in the continuous loop
and by one explicit Euler step per sample in the sampled loop."""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
from oracles import HOME, numpy_tau0

from controllers import CONTROLLERS, CTCGains, STSMCGains
from controllers.base import Controller, Gains
from model.dae import IntegratorOptions
from model.scenarios import LoopSettings, get_scenario
from studies.baselines.scipy_delta import NumpyDelta


def window(res, a, b):
    return (res.t >= a - 1e-12) & (res.t <= b + 1e-12)


# ------------------------------------------------------------------------------------------------ CTC
TIGHT = IntegratorOptions(reltol=1e-9, abstol=1e-11)


def ctc_analytic(t):
    """Exact model, no disturbance: e1'' + Kd e1' + Kp e1 = 0, so from home at rest
    e1(t) = (e0 + (e0' + w e0) t) exp(-w t) with w = sqrt(Kp) = Kd / 2; e0 and e0' = -theta_d'(0) from the
    NumPy kinematics and reference (studies/baselines/scipy_delta.py), not from the workbench."""
    nd = NumpyDelta()
    th_d, dth_d, _ = nd.reference(0.0)
    e0, de0 = nd.ik(HOME) - th_d, -dth_d
    w = np.sqrt(CTCGains().kp)
    t = np.asarray(t, float)[:, None]
    return (e0 + (de0 + w * e0) * t) * np.exp(-w * t)


# the largest |e1 - analytic| measured over 1.5 s: 1.3e-6 rad at the default tolerance (reltol 1e-6, abstol
# 1e-8), 2.9e-9 rad at reltol 1e-9, abstol 1e-11: the bound is a few times each, so it scales with the tolerance
@pytest.mark.parametrize("options, bound", [(None, 5e-6), (TIGHT, 1e-8)], ids=["default-tol", "tight-tol"])
def test_ctc_error_is_the_critically_damped_response(options, bound, closed_loop):
    g = CTCGains()
    np.testing.assert_allclose(g.kd, 2.0 * np.sqrt(g.kp), rtol=1e-15)  # the defaults are critically damped
    loop = closed_loop("ctc", LoopSettings(formulation="ode" if options else None, options=options))
    res = loop.run(g, scenario=1, start="home", duration=1.5, dt=1e-3)
    dev = np.max(np.abs(res.err - ctc_analytic(res.t)))
    assert dev < bound, dev
    assert np.max(np.abs(res.err)) > 0.3  # a real transient, 1e4 times the bound


def test_ctc_default_figures(loops):
    loop = loops["ctc"]
    res = loop.run(scenario=1, start="home", duration=10.0, dt=1e-3)
    conv = res.metrics()["convergence_time"].to_numpy()
    # the analytic response on the same grid: the grid time after its last sample outside 2 mrad
    e = ctc_analytic(res.t)
    want = [res.t[np.flatnonzero(np.abs(e[:, j]) >= 2e-3)[-1] + 1] for j in range(3)]
    np.testing.assert_allclose(conv, want, atol=1e-3 + 1e-12)  # a 1e-6 rad error moves it one sample at most
    np.testing.assert_allclose(conv, (0.121, 0.555, 0.626), atol=2e-3)  # the README's figures
    np.testing.assert_allclose(res.tau0, numpy_tau0("ctc"), rtol=1e-9)
    np.testing.assert_allclose(res.tau0, (-241.27, 48.00, 60.49), atol=0.01)  # the README's figures
    assert np.max(np.abs(res.tau_cmd)) == pytest.approx(np.max(np.abs(res.tau0)))  # the peak is the t = 0 command
    # no independent answer for the scenario-2 RMS (a 10 s NumPy run); the README's figures
    rms = loop.run(scenario=2, start="home", duration=10.0, dt=1e-3).metrics()["rms_err_after_1s"].to_numpy()
    np.testing.assert_allclose(rms, (0.407e-3, 6.42e-3, 4.15e-3), rtol=0.01)


# ------------------------------------------------------------------------------------------------ STSMC
def test_stsmc_default_figures(loops):
    loop = loops["stsmc"]
    res = loop.run(scenario=1, start="home", duration=10.0, dt=1e-3)
    # the README's convergence times (a NumPy run to check them against takes a minute: LSODA on the smoothed
    # sign); the t = 0 command against the NumPy law
    np.testing.assert_allclose(res.metrics()["convergence_time"].to_numpy(), (0.116, 0.548, 0.603), atol=2e-3)
    np.testing.assert_allclose(res.tau0, numpy_tau0("stsmc"), rtol=1e-9)
    np.testing.assert_allclose(res.tau0, (-129.21, 25.20, 29.85), atol=0.01)
    # scenario 2: the step of d1 at 2 s does not show in e1 (docs/controllers.md, Super-twisting)
    r2 = loop.run(scenario=2, start="home", duration=3.0, dt=1e-3)
    around = np.max(np.abs(r2.err[window(r2, 1.9, 2.5)]), axis=0)
    before = np.max(np.abs(r2.err[window(r2, 1.5, 1.9)]), axis=0)
    assert np.all(around < 5e-5)
    assert np.all(around < 1.5 * before)


def test_stsmc_gains_meet_the_super_twisting_conditions():
    """Levant's and Moreno-Osorio's sufficient conditions with L = 15 rad/s^3 (docs/controllers.md)."""
    g, L = STSMCGains(), 15.0
    k1, k2 = np.asarray(g.k1), np.asarray(g.k2)
    assert np.all(k2 > L) and np.all(k1**2 >= 4 * L * (k2 + L) / (k2 - L))
    assert np.all(k2 > 3 * L + 2 * L**2 / k1**2)


def test_stsmc_bound_of_the_perturbation_rate():
    """max |d/dt (Mbar^-1 d)| along the figure-eight, the paper's disturbance without its step: below L."""
    nd = NumpyDelta()

    def w(t):
        th, dth, _ = nd.reference(t)
        d = np.array([0.2 * np.sin(5 * t), 0.15 * np.cos(3 * t), 0.1 * np.sin(7 * t + 1)])
        return np.linalg.solve(nd.terms(th, dth)[0], d)

    h = 1e-5
    rate = np.array([(w(t + h) - w(t - h)) / (2 * h) for t in np.linspace(0.0, 2 * np.pi, 2001)])
    np.testing.assert_allclose(np.max(np.abs(rate), axis=0), (11.73, 6.94, 8.86), atol=0.02)
    assert np.max(np.abs(rate)) < 15.0


@pytest.mark.parametrize("name", ["ctc", "stsmc"])
def test_closed_loop_agrees_with_the_numpy_baseline(name, closed_loop):
    """An independent closed loop (NumPy + solve_ivp, the law's state integrated with it) in scenario 2."""
    loop = closed_loop(name, LoopSettings(formulation="ode", options=TIGHT))
    wb = loop.run(scenario=2, start="home", duration=2.5, dt=1e-2)
    b = NumpyDelta().simulate(name, CONTROLLERS[name].default_gains().to_dict(), 2, 2.5, t_eval=wb.t,
                              method="LSODA", rtol=1e-9, atol=1e-11)
    assert b.status == 0
    assert np.max(np.abs(b.theta - wb.theta)) <= 1e-5


# ------------------------------------------------------------------------------------------------ states
def test_static_laws_have_no_states(loops):
    for name, loop in loops.items():
        if name == "stsmc":
            assert loop.law.n_state == 3 and loop.nx == loop.form.nx + 3
            continue
        assert loop.law.n_state == 0 and loop.nx == loop.form.nx and loop.i_xc == slice(loop.form.nx, loop.form.nx)
        assert loop.law.dynamics.size_out(1) == (0, 1)


def test_the_integrator_carries_the_law_state(loops):
    """x = [plant, v]: the state v in the integrator's output is what makes the command (outputs), and
    v(t) = -k2 * integral of sign_eps(s): checked by the trapezoidal rule on a fine grid."""
    loop = loops["stsmc"]
    g = STSMCGains()
    p = loop.parameters(g, get_scenario(2))
    x0, z0, tau0 = loop.initial_state("home", p)
    assert x0.shape == (loop.nx,) and np.all(x0[loop.i_xc] == 0.0)
    out = loop.integrator(0.5, 1e-4)(x0=x0, z0=z0, p=p)
    X = np.hstack([x0[:, None], np.asarray(out["xf"])])
    t = np.linspace(0.0, 0.5, X.shape[1])
    th, dth, v = X[loop.form.i_theta], X[loop.form.i_dtheta], X[loop.i_xc]
    ref = loop.reference.joint.map(len(t))(t)
    s = (dth - np.asarray(ref[1])) + np.asarray(g.lam)[:, None] * (th - np.asarray(ref[0]))
    rate = -np.asarray(g.k2)[:, None] * s / np.sqrt(s**2 + g.eps**2)
    v_trap = np.concatenate([np.zeros((3, 1)), np.cumsum(0.5 * (rate[:, 1:] + rate[:, :-1]) * np.diff(t), axis=1)], 1)
    assert np.max(np.abs(v - v_trap)) < 1e-4 * np.max(np.abs(v))
    # the command in the loop's outputs is the law of (theta, theta', v)
    Z = np.hstack([z0[:, None], np.asarray(out["zf"])])
    for i in (0, 1000, 4000):
        want = np.asarray(loop.law.law(t[i], th[:, i], dth[:, i], v[:, i], g.vector())).ravel()
        got = np.asarray(loop.outputs(t[i], X[:, i], Z[:, i], p)[4]).ravel()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_tracked_costs_equal_the_dense_metrics_with_a_law_state(loops):
    loop = loops["stsmc"]
    dense = loop.run(scenario=2, duration=3.0, dt=1e-3).metrics()
    cost = loop.run(scenario=2, duration=3.0, track=True)
    np.testing.assert_allclose(cost.convergence, dense["convergence_time"].to_numpy(), atol=1e-12)
    np.testing.assert_allclose(cost.rms_late, dense["rms_err_after_1s"].to_numpy(), rtol=1e-6)


def test_sampled_state_is_one_euler_step_per_sample(loop_for):
    """Scenario 3 (1 kHz, one-sample delay): v_{k+1} = v_k + Ts v'(t_k, measurement_k, v_k), and the
    command held over sample k + 1 is the law at sample k with v_k; rebuilt here from the output rows."""
    sc = get_scenario(3)
    loop = loop_for("stsmc", sc)
    res = loop.run(scenario=sc, duration=0.3, dt=1e-3)
    Ts = 1.0 / sc.settings.sample_rate
    k = STSMCGains().vector()
    v = np.zeros(3)
    for i in range(len(res.t) - 1):
        tau, vdot = (np.asarray(a).ravel() for a in loop.law.dynamics(res.t[i], res.theta_meas[i], res.dtheta[i], v, k))
        np.testing.assert_allclose(res.tau_cmd[i + 1], tau, rtol=1e-10, atol=1e-10 * np.max(np.abs(tau)))
        v = v + Ts * vdot
    assert np.max(np.abs(v)) > 1.0  # the state did move (so the check above involves it)


def test_lagrange_formulation_carries_the_law_state(loops, closed_loop):
    loop = closed_loop("stsmc", LoopSettings(formulation="lagrange"))
    assert loop.nx == 12 + 3
    ref = loops["stsmc"].run(scenario=2, duration=1.0, dt=1e-2)
    res = loop.run(scenario=2, duration=1.0, dt=1e-2)
    assert np.max(np.abs(res.theta - ref.theta)) < 1e-4
    np.testing.assert_allclose(res.tau0, ref.tau0, rtol=1e-12)


def test_a_law_with_states_must_give_their_derivative(robot):
    from model.trajectories import make_reference

    @dataclass(frozen=True)
    class OneGain(Gains):
        diagonal: ClassVar[tuple[str, ...]] = ("kp",)
        kp: tuple[float, float, float] = (1.0, 1.0, 1.0)

    class NoRhs(Controller):
        name = "no-rhs"
        gains_cls = OneGain
        n_state = 2

        def torque(self, s, k):
            return -k["kp"] * s["e1"]

    with pytest.raises(NotImplementedError, match="state_rhs"):
        NoRhs(robot, make_reference("figure8", robot))
