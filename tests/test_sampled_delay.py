"""The sampled loop with a one-sample delay: the command applied over sample k is the law evaluated
at sample k - 1, on every output row, the row at t = T included."""

import numpy as np
import pytest

from controllers import BSMCGains
from model.scenarios import get_scenario

T = 0.5  # s


@pytest.fixture(scope="module")
def run(loop_for):
    sc = get_scenario(3)  # 1 kHz, one-sample delay, 30 N m saturation; no noise or quantisation, plant velocity
    assert sc.drive.delay and sc.drive.noise_sigma == 0 and sc.drive.encoder_counts is None
    assert sc.drive.velocity == "plant"
    loop = loop_for("bsmc", sc)  # ClosedLoop("bsmc", sc.settings)
    res = loop.run(scenario=sc, duration=T, dt=1e-3)
    return loop, sc, res


def law_at(loop, res, rows):
    """The law, evaluated independently at output rows (the measurements of those rows), (len(rows), 3) N m."""
    k = BSMCGains().vector()
    return np.array([np.asarray(loop.law.law(res.t[i], res.theta_meas[i], res.dtheta[i], k)).ravel() for i in rows])


def test_last_row_holds_the_command_computed_one_sample_earlier(run):
    loop, sc, res = run
    Ts = 1.0 / sc.settings.sample_rate
    assert res.t[-1] == pytest.approx(T, abs=1e-12) and res.t[-2] == pytest.approx(T - Ts, abs=1e-12)
    np.testing.assert_array_equal(res.theta_meas, res.theta)  # what the law measured is the plant's angle
    held, fresh = law_at(loop, res, [-2, -1])
    np.testing.assert_allclose(res.tau_cmd[-1], held, rtol=1e-12, atol=1e-12 * np.max(np.abs(held)))
    # the fresh command (the law at t = T) is another number (here ~4e-4 relative), far outside that tolerance
    assert np.max(np.abs(fresh - held)) > 1e-6 * np.max(np.abs(held))
    # what the drive applies at t = T is that held command, saturated at 30 N m
    np.testing.assert_allclose(res.tau[-1], np.clip(res.tau_cmd[-1], -30.0, 30.0), rtol=1e-12, atol=1e-12)


def test_every_row_holds_the_previous_samples_command(run):
    loop, sc, res = run
    assert len(res.t) == round(T * sc.settings.sample_rate) + 1  # one row per sample, plus t = T
    want = law_at(loop, res, range(len(res.t) - 1))
    np.testing.assert_allclose(res.tau_cmd[1:], want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))


def test_the_sampled_loop_needs_only_the_graph_and_carries_its_state_by_name(run):
    """A SampledLoop built from a LoopGraph alone (no ClosedLoop) runs the same numbers; its state's named blocks
    hold what their names say: the plant at the next sample, the sample's measurement and its fresh command."""
    from controllers.graph import LoopGraph
    from controllers.sampled import SampledLoop

    loop, sc, res = run
    own = SampledLoop(LoopGraph("bsmc", loop.settings, loop.params), sc.settings.sample_rate, T)
    again = own.run(BSMCGains(), sc, dt=1e-3)
    for f in ("t", "theta", "dtheta", "tau", "tau_cmd", "theta_meas", "ise", "effort"):
        np.testing.assert_array_equal(getattr(again, f), getattr(res, f))
    P = own.graph.parameters(BSMCGains(), sc)
    Xs, _, tau_now = own.sim(own.initial_state("home"), np.vstack([np.arange(own.N) * own.Ts, np.zeros((3, own.N))]),
                             P)
    parts = own.states.split(np.asarray(Xs))  # one column per sample, after it
    np.testing.assert_array_equal(own.form.joints(parts["plant"])[0].T, res.theta[1:])
    np.testing.assert_array_equal(parts["theta_meas"].T, res.theta_meas[:-1])
    np.testing.assert_array_equal(parts["tau_cmd"], np.asarray(tau_now))
    np.testing.assert_array_equal(res.tau_cmd[1:], np.asarray(tau_now).T)  # with the delay, held one sample
