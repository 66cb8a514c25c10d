"""The independent NumPy/SciPy implementation against the workbench: a cross-check of both."""

import numpy as np
import pytest

from controllers import CONTROLLERS
from model.dae import IntegratorOptions
from model.scenarios import LoopSettings
from studies.baselines.scipy_delta import NumpyDelta


@pytest.fixture(scope="module")
def nd():
    return NumpyDelta()


def test_kinematics_agree(nd, robot):
    for p in ([0, 0, -0.7], [0.3, 0.1, -0.7], [-0.15, 0.2, -0.8]):
        th = nd.ik(np.array(p, float))
        np.testing.assert_allclose(th, robot.inverse_kinematics(p), atol=1e-13)
        np.testing.assert_allclose(nd.fk(th), p, atol=1e-12)
    th = np.array([0.3, 0.5, 0.2])
    dth = np.array([0.4, -1.0, 0.7])
    p = robot.forward_kinematics(th)
    M, c, g, _ = (np.asarray(v) for v in robot.reduced(th, dth, p))
    M2, c2, g2 = nd.terms(th, dth)
    np.testing.assert_allclose(M2, M, rtol=1e-12)
    np.testing.assert_allclose(c2, c.ravel(), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(g2, g.ravel(), rtol=1e-12)


def test_reference_derivatives_agree(nd, loops):
    ref = loops["bsmc"].reference
    for t in (0.0, 0.0013, 0.7, 2.9):
        a = [np.asarray(v).ravel() for v in ref.joint(t)]
        b = nd.reference(t)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_allclose(y, x, rtol=1e-10, atol=1e-11)


def test_bsmc_scenario2_agrees_to_1e5_over_10s(nd, closed_loop):
    loop = closed_loop("bsmc", LoopSettings(options=IntegratorOptions(reltol=1e-9, abstol=1e-11)))
    wb = loop.run(scenario=2, dt=1e-2)
    gains = CONTROLLERS["bsmc"].default_gains().to_dict()
    b = nd.simulate("bsmc", gains, 2, 10.0, t_eval=wb.t, method="BDF", rtol=1e-7, atol=1e-9)
    assert b.status == 0
    assert np.max(np.abs(b.theta - wb.theta)) <= 1e-5
