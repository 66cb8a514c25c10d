import math

import numpy as np
import pytest
from oracles import numpy_tau0
from scipy.integrate import simpson

from controllers import PDGains
from controllers.results import convergence_time
from model.dae import IntegratorOptions
from model.scenarios import LoopSettings, get_scenario


@pytest.fixture(scope="module")
def bsmc_runs(loops):
    return {sc: loops["bsmc"].run(scenario=sc, dt=1e-3) for sc in (1, 2)}


@pytest.mark.parametrize("sc", [1, 2])
def test_bsmc_paper_convergence_times(bsmc_runs, sc):
    m = bsmc_runs[sc].metrics()
    t = m["convergence_time"].to_numpy()
    assert abs(t[0] - 0.11) <= 0.02
    assert abs(t[1] - 0.6) <= 0.1 and abs(t[2] - 0.6) <= 0.1


def test_bsmc_t0_torque_spike(bsmc_runs, loops):
    # the NumPy law on the NumPy model at home, at rest (tests/oracles.py)
    want, want_lyap = numpy_tau0("bsmc"), numpy_tau0("bsmc-lyap")
    np.testing.assert_allclose(bsmc_runs[1].tau[0], want, rtol=1e-9)
    lyap = loops["bsmc-lyap"].run(scenario=1, duration=0.01, dt=1e-3)
    np.testing.assert_allclose(lyap.tau[0], want_lyap, rtol=1e-9)
    # docs/controllers.md: eq. (36) about (-6370, 1522, 2720), the variant about (-121, 34, 36)
    np.testing.assert_allclose(want, [-6370, 1522, 2720], rtol=2e-3)
    np.testing.assert_allclose(want_lyap, [-121, 34, 36], rtol=2e-2)
    # peak metrics include t = 0, where the command peaks
    assert bsmc_runs[1].metrics()["peak_tau"].to_numpy() == pytest.approx(np.abs(want), rel=1e-9)


TIGHT = IntegratorOptions(reltol=1e-9, abstol=1e-11)


@pytest.mark.parametrize("other", ["lagrange", "ode"])
def test_reduced_and_other_closed_loops_agree(other, closed_loop):
    a = closed_loop("bsmc", LoopSettings("reduced", options=TIGHT))
    b = closed_loop("bsmc", LoopSettings(other, options=TIGHT))
    ra = a.run(scenario=2, duration=2.0, dt=1e-3)
    rb = b.run(scenario=2, duration=2.0, dt=1e-3)
    assert np.max(np.abs(ra.theta - rb.theta)) <= 1e-6
    np.testing.assert_allclose(rb.p, ra.p, atol=1e-6)


def test_default_tolerance_is_within_1e5_of_tight_run(bsmc_runs, closed_loop):
    tight = closed_loop("bsmc", LoopSettings(options=IntegratorOptions(reltol=1e-10, abstol=1e-12)))
    ref = tight.run(scenario=2, dt=1e-3)  # must succeed: the check on the IK trap
    assert np.max(np.abs(bsmc_runs[2].theta - ref.theta)) <= 1e-5
    ode = closed_loop("bsmc", LoopSettings("ode")).run(scenario=2, dt=1e-3)  # the speed switch
    assert np.max(np.abs(ode.theta - ref.theta)) <= 1e-5


def test_quadrature_ise_matches_simpson(loops):
    res = loops["bsmc"].run(scenario=2, dt=1e-4)
    e = res.err
    for j in range(3):
        ise = simpson(e[:, j] ** 2, x=res.t)
        assert res.ise[j] == pytest.approx(ise, rel=1e-5)
        assert res.iae[j] == pytest.approx(simpson(np.abs(e[:, j]), x=res.t), rel=1e-4)
    eff = simpson(np.sum(res.tau**2, axis=1), x=res.t)
    # the t = 0 spike decays within ~1 ms, which a 0.1 ms grid resolves only roughly
    assert np.sum(res.effort) == pytest.approx(eff, rel=2e-2)


def test_cost_only_run_matches_dense_run(loops, bsmc_runs):
    c = loops["bsmc"].run(scenario=2)
    np.testing.assert_allclose(c.ise, bsmc_runs[2].ise, rtol=1e-6)
    assert c.cost("ise") == pytest.approx(float(np.sum(c.ise)))


def test_scenario2_disturbance_matches_formula(bsmc_runs):
    res = bsmc_runs[2]
    t = res.t
    d1 = 0.2 * np.sin(5 * t) + 0.1 * (t >= 2.0)
    d2 = 0.15 * np.cos(3 * t)
    d3 = 0.1 * np.sin(7 * t + 1)
    np.testing.assert_allclose(res.d, np.c_[d1, d2, d3], atol=1e-15)
    np.testing.assert_array_equal(bsmc_runs[1].d, 0.0)


def test_disturbance_scale_and_random(loops):
    half = get_scenario(2, scale=0.5)
    r = loops["pd"].run(scenario=half, duration=1.0, dt=1e-2)
    np.testing.assert_allclose(r.d[:, 1], 0.075 * np.cos(3 * r.t), atol=1e-15)
    a = loops["pd"].run(scenario=get_scenario(2, "random", seed=3), duration=1.0, dt=1e-2)
    b = loops["pd"].run(scenario=get_scenario(2, "random", seed=3), duration=1.0, dt=1e-2)
    c = loops["pd"].run(scenario=get_scenario(2, "random", seed=4), duration=1.0, dt=1e-2)
    np.testing.assert_array_equal(a.d, b.d)
    assert np.max(np.abs(a.d - c.d)) > 1e-3


def test_convergence_time_definition():
    t = np.linspace(0, 1, 11)
    e = np.array([0.1, 0.01, 0.001, 0.003, 0.001, 0, 0, 0, 0, 0, 0])
    assert convergence_time(t, e) == pytest.approx(0.4)  # stays below 2 mrad from t = 0.4 on
    assert math.isnan(convergence_time(t, np.full(11, 0.01)))
    assert convergence_time(t, np.zeros(11)) == 0.0


def test_weak_pd_never_converges(loops):
    weak = PDGains(kp=(120.0,) * 3, kd=(12.0,) * 3)
    m = loops["pd"].run(weak, scenario=1, dt=1e-3).metrics()
    assert np.isnan(m["convergence_time"].to_numpy()[1:]).all()
    bsp = loops["bsp"].run(scenario=2, dt=1e-3).metrics()
    assert bsp["rms_err_after_1s"].min() > 1e-3  # backstepping keeps an error under the disturbance


def test_bsmc_beats_pd_and_backstepping_in_scenario2(loops, bsmc_runs):
    rms = {n: loops[n].run(scenario=2, dt=1e-3).metrics()["rms_err_after_1s"].max() for n in ("pd", "bsp")}
    bsmc = bsmc_runs[2].metrics()["rms_err_after_1s"].max()
    assert bsmc < rms["bsp"] / 3
    assert bsmc < 1e-3 and rms["pd"] < 5e-3


def test_excess_quadrature(loops):
    c = loops["bsmc"].run(scenario=1, tau_limit=100.0)
    assert np.all(c.excess > 0)
    c = loops["bsmc"].run(scenario=1, tau_limit=1e4)
    np.testing.assert_array_equal(c.excess, 0.0)


def test_bad_run_inputs(loops):
    with pytest.raises(ValueError, match="start"):
        loops["pd"].run(start="moon")
    with pytest.raises(ValueError, match="duration"):
        loops["pd"].run(duration=-1.0)
    with pytest.raises(ValueError, match="scenario: 99 does not exist"):
        loops["pd"].run(scenario=99)


def test_solver_warnings_are_collected_not_hidden(closed_loop):
    """With warnings on, what SUNDIALS prints is counted into the result (and named in a failure) instead of
    being suppressed: a run starved of steps fails and says what the solver said."""
    from controllers.closed_loop import SimulationError

    ok = closed_loop("pd", LoopSettings("ode", options=IntegratorOptions(reltol=1e-6, abstol=1e-8, warnings=True)))
    assert ok.run(scenario=1, duration=1.0).warnings == ()  # a clean run: nothing said
    starved = closed_loop("pd", LoopSettings("ode", options=IntegratorOptions(max_num_steps=20, warnings=True)))
    with pytest.raises(SimulationError, match="the solver said: At t = "):
        starved.run(scenario=1, duration=1.0)


def test_a_vector_layout_splits_and_joins_by_name():
    import casadi as ca

    from controllers.layout import VectorLayout

    lay = VectorLayout((("a", 2), ("empty", 0), ("b", 3)))
    assert lay.size == 5 and lay.slice("b") == slice(2, 5) and lay.slice("empty") == slice(2, 2)
    v = ca.SX.sym("v", 5)
    parts = lay.split(v)
    assert list(parts) == ["a", "empty", "b"] and parts["empty"].numel() == 0
    assert ca.is_equal(lay.join(parts), v, 1)
    rows = lay.split(np.arange(10.0).reshape(5, 2))  # a numeric array: its rows
    np.testing.assert_array_equal(rows["b"], [[4, 5], [6, 7], [8, 9]])
    with pytest.raises(ValueError, match="expected 5 entries, got 4"):
        lay.split(ca.SX.sym("w", 4))
    with pytest.raises(KeyError, match=r"missing \['b'\]"):
        lay.join({"a": parts["a"], "empty": parts["empty"]})
    with pytest.raises(ValueError, match="block 'b': expected 3 entries, got 2"):
        lay.join({**parts, "b": parts["a"]})


def test_both_loops_build_on_one_graph(loop_for):
    """The sampled loop takes the continuous loop's LoopGraph (law, reference, robots, parameters) and lays out
    its state by name; the continuous loop's state is the formulation's, then the law's own."""
    sc = get_scenario(3)
    loop = loop_for("stsmc", sc)  # a law with states of its own
    samp = loop.sampled(0.5)
    g = samp.graph
    assert g is loop.graph
    assert (loop.law, loop.layout, loop.reference, loop.plant, loop.gains_cls) == (
        g.law, g.layout, g.reference, g.plant, g.gains_cls)
    assert loop.states.names == ("plant", "xc") and loop.states.slice("xc") == loop.i_xc
    assert loop.nx == loop.form.nx + g.n_xc and g.n_xc == loop.law.n_state > 0
    assert samp.states.names == ("plant", "quad", "theta_meas", "v_filtered", "tau_cmd", "xc")
    assert samp.states.size == 6 + 15 + 9 + g.n_xc and samp.states.slice("xc").stop == samp.states.size
