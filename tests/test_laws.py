"""The control laws point by point against the independent NumPy formulas (a law's own states and
their derivative included), and the README's convergence times of the PD and backstepping defaults."""

from pathlib import Path

import numpy as np
import pytest

from controllers import CONTROLLERS
from studies.baselines.scipy_delta import NumpyDelta

ROOT = Path(__file__).resolve().parents[1]
NAMES = list(CONTROLLERS)


@pytest.fixture(scope="module")
def nd():
    return NumpyDelta()


def random_gains(cls, rng):
    """Other gains on every joint (so a mixed-up joint or gain order shows), phi included."""
    g = cls.default_gains()
    d = {n: [v * f for v, f in zip(vals, rng.uniform(0.5, 2.0, 3), strict=True)] if isinstance(vals, list)
         else vals * rng.uniform(0.5, 2.0) for n, vals in g.to_dict().items()}
    return cls.gains_cls.from_dict(d)


@pytest.mark.parametrize("name", NAMES)
def test_law_matches_the_numpy_formula_pointwise(name, loops, nd):
    rng = np.random.default_rng(42)
    ctrl = loops[name].law
    cls = CONTROLLERS[name]
    gain_sets = [cls.default_gains(), random_gains(cls, rng), random_gains(cls, rng)]
    n = 0
    for gains in gain_sets:
        k, gd = gains.vector(), gains.to_dict()
        for t in rng.uniform(0.0, 10.0, 6):
            th_d, dth_d, _ = nd.reference(t)
            # near the trajectory: up to ~0.1 rad and ~1 rad/s off, so that sat() is both in and out of its layer
            th = th_d + rng.normal(0.0, 0.05, 3)
            dth = dth_d + rng.normal(0.0, 0.5, 3)
            mbar, cbar, gbar = nd.terms(th, dth)
            xc = rng.normal(0.0, 2.0, ctrl.n_state)  # the law's own states (stsmc: v, rad/s^2); none for most
            want = nd.law(name, gd, t, th, dth, mbar, cbar, gbar, xc if ctrl.n_state else None)
            got = np.asarray(ctrl.law(t, th, dth, xc, k) if ctrl.n_state else ctrl.law(t, th, dth, k)).ravel()
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)),
                                       err_msg=f"{name} at t={t}, gains {gd}")
            tau, xc_dot = (np.asarray(v).ravel() for v in ctrl.dynamics(t, th, dth, xc, k))  # what the loops call
            np.testing.assert_array_equal(tau, got)
            want_dot = nd.state_rhs(name, gd, t, th, dth, xc)
            assert xc_dot.shape == want_dot.shape == (ctrl.n_state,)
            np.testing.assert_allclose(xc_dot, want_dot, rtol=1e-12, atol=1e-12 * np.max(np.abs(want_dot), initial=0))
            n += 1
    assert n == 18


# README, "Controllers and default gains": scenario 1 from home, joints 1/2/3
README_CONVERGENCE = {
    "pd": ("0.91 / 0.88 / 0.98 s", (0.91, 0.88, 0.98)),
    "bsp": ("0.31 / 0.58 / 0.66 s", (0.31, 0.58, 0.66)),
}


@pytest.mark.parametrize("name", list(README_CONVERGENCE))
def test_readme_convergence_times_of_the_default_gains(name, loops, nd):
    text, claimed = README_CONVERGENCE[name]
    assert text in (ROOT / "README.md").read_text(), "the README no longer states these times"
    res = loops[name].run(scenario=1, start="home", duration=10.0, dt=1e-3)
    conv = res.metrics()["convergence_time"].to_numpy()
    # the definition, on the 1 ms grid: the earliest time after which |e1| < 2 mrad to the end
    for j in range(3):
        outside = np.flatnonzero(~(np.abs(res.err[:, j]) < 2e-3))
        assert 0 < outside[-1] + 1 < len(res.t)
        assert conv[j] == pytest.approx(res.t[outside[-1] + 1], abs=1e-12)
    np.testing.assert_allclose(conv, claimed, rtol=0, atol=0.02)
    # and the same times from the independent NumPy closed loop (solve_ivp), over the first 1.5 s: a workbench
    # error that left the band again later would give a later time than this
    t = res.t[res.t <= 1.5 + 1e-12]
    b = nd.simulate(name, CONTROLLERS[name].default_gains().to_dict(), 1, 1.5, t_eval=t, method="LSODA",
                    rtol=1e-8, atol=1e-10)
    assert b.status == 0
    e = b.theta - np.array([nd.reference(ti)[0] for ti in b.t])
    want = [b.t[np.flatnonzero(np.abs(e[:, j]) >= 2e-3)[-1] + 1] for j in range(3)]
    np.testing.assert_allclose(conv, want, rtol=0, atol=1e-3 + 1e-12)  # one 1 ms sample at most
