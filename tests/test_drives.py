"""Real drives (scenarios 3 and 4): saturation, zero-order hold, sensing, mismatch."""

import numpy as np
import pandas as pd
import pytest

from controllers import CONTROLLERS
from model.dae import IntegratorOptions
from model.scenarios import SCENARIOS, Drive, LoopSettings, Scenario, get_scenario
from tuning.cli import run_cli


@pytest.fixture(scope="module")
def bsmc(loop_for):
    """run(scenario=..., ...) on the BSMC loop built for that scenario's settings."""

    class Runner:
        def run(self, scenario, **kw):
            sc = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
            return loop_for("bsmc", sc).run(scenario=sc, **kw)

    return Runner()


def test_scenarios_3_and_4_are_registered():
    s3, s4 = SCENARIOS[3].drive, SCENARIOS[4].drive
    assert (s3.tau_max, SCENARIOS[3].settings.sample_rate, s3.delay) == (30.0, 1000.0, True)
    assert SCENARIOS[3].disturbance.kind == "paper"
    assert (s4.m_load, s4.encoder_counts, s4.noise_sigma) == (0.3, 2**17, 1e-4)
    assert (s4.tau_max, SCENARIOS[4].settings.sample_rate, s4.delay) == (30.0, 1000.0, True)
    assert SCENARIOS[1].drive == Drive() and SCENARIOS[2].drive == Drive()
    assert SCENARIOS[1].settings == LoopSettings() == SCENARIOS[2].settings


def test_saturation_in_the_csv(tmp_path, capsys):
    from studies.simulate import main

    csv = tmp_path / "s3.csv"
    assert run_cli(main, ["--controller", "bsmc", "--scenario", "3", "--duration", "2", "--csv", str(csv)]) == 0
    stdout = capsys.readouterr().out
    df = pd.read_csv(csv)
    tau = df[["tau1", "tau2", "tau3"]].to_numpy()
    cmd = df[["tau_cmd1", "tau_cmd2", "tau_cmd3"]].to_numpy()
    assert np.max(np.abs(tau)) <= 30.0 + 1e-12
    assert np.max(np.abs(cmd)) > 1000.0  # what was asked
    np.testing.assert_allclose(tau, np.clip(cmd, -30, 30), atol=1e-12)
    frac = np.mean(np.abs(cmd) > 30.0, axis=0)
    line = [ln for ln in stdout.splitlines() if ln.strip().startswith("bsmc ")]
    assert len(line) == 3
    printed = [float(ln.split()[-1]) for ln in line]
    np.testing.assert_allclose(printed, frac, atol=6e-4)  # 4 significant digits in the table
    assert "theta_meas1" in df.columns


def test_zero_order_hold_is_piecewise_constant(bsmc):
    sc = get_scenario(3, sample_rate=250.0)  # 4 ms samples, 1 ms substeps, 30 N m
    res = bsmc.run(scenario=sc, duration=0.5, dt=1e-3)
    tau = res.tau_cmd
    k = np.arange(len(res.t))
    changes = np.flatnonzero(np.any(np.diff(tau, axis=0) != 0, axis=1)) + 1
    assert len(changes) > 50 and np.all(k[changes] % 4 == 0)  # only at sample instants


def test_fast_sampling_approaches_the_continuous_loop(bsmc, closed_loop):
    offset = np.array([0.01, -0.01, 0.01])  # 10 mrad off the reference
    cont = closed_loop("bsmc", LoopSettings(options=IntegratorOptions(reltol=1e-9, abstol=1e-11))).run(
        scenario=2, start="reference", duration=2.0, dt=1e-3, offset=offset)
    fast = bsmc.run(scenario=get_scenario(2, sample_rate=20_000.0), start="reference", duration=2.0, dt=1e-3,
                    offset=offset)
    assert np.max(np.abs(fast.theta - cont.theta)) <= 1e-4
    slow = bsmc.run(scenario=get_scenario(2, sample_rate=200.0), start="reference", duration=2.0, dt=5e-3,
                    offset=offset)
    assert np.max(np.abs(slow.theta - cont.theta[::5])) > 1e-4  # the test can tell the difference


def test_noise_reproducible_per_seed(bsmc):
    a = bsmc.run(scenario=get_scenario(4), duration=1.0, dt=1e-3)
    b = bsmc.run(scenario=get_scenario(4), duration=1.0, dt=1e-3)
    c = bsmc.run(scenario=get_scenario(4, noise_seed=5), duration=1.0, dt=1e-3)
    np.testing.assert_array_equal(a.theta, b.theta)
    assert np.max(np.abs(a.theta - c.theta)) > 1e-6
    q = 2 * np.pi / 2**17
    np.testing.assert_allclose(a.theta_meas / q, np.round(a.theta_meas / q), atol=1e-6)  # on the encoder grid


def test_mismatch_factor_one_reproduces_the_nominal_run(loops, closed_loop):
    loop = loops["bsmc-lyap"]
    nominal = loop.run(scenario=2)
    same = loop.run(scenario=get_scenario(2, mismatch_m1=1.0, mismatch_m_b=1.0, mismatch_I_ly=1.0, m_load=0.0))
    np.testing.assert_array_equal(nominal.ise, same.ise)
    heavier = loop.run(scenario=get_scenario(2, m_load=0.3))
    assert abs(heavier.cost() - nominal.cost()) > 1e-6
    # the payload as a parameter equals a plant built with it
    built = closed_loop("bsmc-lyap", params=loop.params.replace(m_load=0.3), nominal=loop.params)
    np.testing.assert_allclose(built.run(scenario=2).ise, heavier.ise, rtol=1e-7)


def test_friction_and_velocity_limit(loops):
    loop = loops["pd"]
    free = loop.run(scenario=1, duration=2.0, dt=1e-3)
    fr = loop.run(scenario=get_scenario(1, viscous=0.5, coulomb=0.3), duration=2.0, dt=1e-3)
    assert np.max(np.abs(fr.theta - free.theta)) > 1e-5
    lim = loop.run(scenario=get_scenario(1, v_max=1.0), duration=2.0, dt=1e-3)
    assert np.max(np.abs(free.dtheta)) > 1.5
    fast = np.abs(lim.dtheta) >= 1.0
    assert fast.any()  # gravity and coupling still carry joints past it: the drive only cuts its own torque
    assert np.all(lim.tau[fast] * lim.dtheta[fast] <= 1e-9)  # it never pushes a joint beyond v_max


def test_soft_start_removes_the_t0_spike(closed_loop):
    soft = closed_loop("bsmc", LoopSettings(soft_start=0.5))
    res = soft.run(scenario=get_scenario(2, soft_start=0.5), dt=1e-3)
    assert np.max(np.abs(res.tau_cmd)) < 50.0  # against 6370 N m from home without it
    assert res.metrics()["rms_err_after_1s"].max() < 2e-3
    with pytest.raises(ValueError, match="soft_start"):
        soft.run(scenario=2)


@pytest.mark.parametrize("name", list(CONTROLLERS))
@pytest.mark.parametrize("sc", [3, 4])
def test_every_controller_runs_on_real_drives(name, sc, loop_for):
    res = loop_for(name, sc).run(scenario=sc, duration=2.0, dt=1e-3)
    assert res.meta["formulation"] == "ode+rk4 (h = 1 ms)" and res.meta["sample_rate"] == 1000.0
    assert np.all(np.isfinite(res.theta)) and np.max(np.abs(res.tau)) <= 30.0 + 1e-12


def test_drive_validation(loops):
    with pytest.raises(ValueError, match="tau_max"):
        Drive(tau_max=-1.0)
    with pytest.raises(ValueError, match="sample_rate"):
        get_scenario(2, noise_sigma=1e-4)
    with pytest.raises(ValueError, match="velocity"):
        Drive(velocity="psychic")
    with pytest.raises(ValueError, match="formulation"):
        get_scenario(3, formulation="reduced")  # a sampled loop runs ode+rk4: asked for explicitly, refused
    with pytest.raises(ValueError, match="sample_rate"):
        loops["pd"].run(scenario=3)  # a continuous loop does not silently become a sampled one
