"""Your robot (docs/identify.md): the plant in the problem (a DeltaParams with per-joint friction, a drive flag
over the file), studies.identify on a simulated log of a known robot, bad logs refused with exit 2."""

import numpy as np
import pytest

from controllers.drive import drive_values
from model import DeltaParams, DeltaRobot
from model.scenarios import Drive
from studies import identify
from studies.experiments.identify import TRUTH, simulated_log
from studies.identify import LogLoop, Regressor, bootstrap, fit, phys_of
from tuning import Problem
from tuning.cli import run_cli
from tuning.gains_io import load_gains


def test_the_regressor_times_the_parameters_is_the_models_torque_plus_friction():
    """Y(theta, theta', theta'') p against the inverse dynamics written out from the model's terms, Mbar theta'' +
    cbar + gbar, plus the plant's friction as controllers.drive applies it, at random states."""
    robot = DeltaRobot()
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.2, 0.2, (50, 3)) + [0, 0, -0.7]
    th = np.array([robot.inverse_kinematics(p) for p in P])
    dth, ddth = rng.uniform(-2, 2, (50, 3)), rng.uniform(-20, 20, (50, 3))
    eps = 0.01
    Y = Regressor(robot)(th, dth, ddth, eps)
    params = DeltaParams(m_load=0.2, I_ly=0.02, viscous=[0.05, 0.06, 0.07], coulomb=[0.1, 0.2, 0.3])
    plant = DeltaRobot(params)
    for k in range(50):
        p = robot.forward_kinematics(th[k])
        M, c, g, _ = (np.asarray(v) for v in plant.reduced(th[k], dth[k], p))
        friction = np.asarray(params.viscous) * dth[k] + np.asarray(params.coulomb) * np.tanh(dth[k] / eps)
        expect = M @ ddth[k] + c.ravel() + g.ravel() + friction
        assert np.allclose(Y[k] @ phys_of(params), expect, rtol=1e-10, atol=1e-10)


def test_friction_is_per_joint_and_a_drive_value_replaces_the_files():
    P = DeltaParams(viscous=[0.05, 0.06, 0.07], coulomb=0.1)
    assert P.viscous == (0.05, 0.06, 0.07) and P.coulomb == (0.1, 0.1, 0.1)
    assert DeltaParams.from_dict(P.to_dict()) == P
    assert DeltaParams.from_dict({"m1": 0.416}) == DeltaParams()  # a model section written before: no friction
    robot = DeltaRobot(P)
    assert np.allclose(drive_values(Drive(), robot)["viscous"], [0.05, 0.06, 0.07])
    assert drive_values(Drive(viscous=0.2), robot)["viscous"] == 0.2
    with pytest.raises(ValueError, match="viscous"):
        DeltaParams(viscous=[0.1, 0.2])


def test_the_plant_reaches_the_config_the_name_the_objective_and_the_yaml(tmp_path):
    base = Problem(scenarios=(2,))
    assert base.config()["params"] is None and base.study_name() == "bsmc-s2-ise"  # today's studies: unchanged
    p = Problem(scenarios=(2,), params=TRUTH)
    assert p.config()["params"] == TRUTH.to_dict()
    assert p.study_name().startswith("bsmc-s2-ise-robot") and p.objective().params == TRUTH
    assert Problem(scenarios=(2,), params=DeltaParams()).params is None  # the paper's robot, named one way
    from tuning import tune

    res = tune(p.replace(duration=2.0), n_trials=2, seed=0)
    path = res.save(tmp_path / "g.yaml")
    assert load_gains(path).model == TRUTH


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A 10-s figure-eight log of the issue's robot (seed 1), and a held-out circle log, as CSV files."""
    d = tmp_path_factory.mktemp("logs")
    for name, traj, seed in (("eight", "figure8", 1), ("circle", "circle", 1001)):
        log = simulated_log(seed, traj)
        cols = {"t": log.t, **{f"theta_meas{j + 1}": log.theta[:, j] for j in range(3)},
                **{f"tau{j + 1}": log.tau[:, j] for j in range(3)},
                **{f"theta{j + 1}": log.theta[:, j] + 1.0 for j in range(3)}}  # must not be used: the sensed are
        import pandas as pd

        pd.DataFrame(cols).to_csv(d / f"{name}.csv", index=False)
    return d


def test_a_simulated_log_of_a_known_robot_is_recovered(logs):
    """Masses within 0.5 %, friction within 6 % (docs/identify.md: over 20 seeds the worst was 0.33 % and 5.2 %)."""
    log = identify.read_log(logs / "eight.csv")
    f = fit([log])
    err = (f.estimate - phys_of(TRUTH)) / phys_of(TRUTH)
    assert np.all(np.abs(err[:3]) < 0.005), err
    assert np.all(np.abs(err[3:]) < 0.06), err


def test_the_bootstrap_subtracts_the_methods_own_bias(logs):
    """Without it m_p and joint 1's viscous coefficient are off by the same sign in every seed (docs/identify.md);
    three simulated logs of the loop on the fitted robot estimate that bias."""
    from model.scenarios import get_scenario
    from model.trajectories import resolve_trajectory
    from studies.experiments.identify import PAPER

    log = identify.read_log(logs / "eight.csv")
    f0 = fit([log])
    loop = LogLoop("bsmc", None, get_scenario(4, "none", m_load=0.0), resolve_trajectory("figure8"), PAPER)
    f = bootstrap(f0, [log], PAPER, loop, 3)
    truth = phys_of(TRUTH)
    raw, corrected = np.abs(f0.estimate - truth) / truth, np.abs(f.estimate - truth) / truth
    for i in (1, 3):  # m_p, viscous1
        assert corrected[i] < 0.5 * raw[i], (i, raw[i], corrected[i])
    # the plain interval misses m_p by more than 3 sigma (the calibration of the bootstrap's intervals is a
    # statistic over seeds: python -m studies.experiments identify, docs/identify.md)
    assert abs(f0.estimate[1] - truth[1]) > 3 * f0.stderr[1]
    assert np.all(np.isfinite(f.stderr) & (f.stderr > 0))


def test_the_command_writes_a_robot_that_params_reads_and_validates_on_a_held_out_log(logs, tmp_path, capsys):
    out = tmp_path / "robot.yaml"
    rc = run_cli(identify.main, ["--log", str(logs / "eight.csv"), "--out", str(out), "--validate",
                                 str(logs / "circle.csv"), "--scenario", "4", "--m-load", "0", "--disturbance", "none",
                                 "--noise-seed", "1001"])
    text = capsys.readouterr().out
    assert rc == 0, text
    fitted = DeltaParams.from_yaml(out)
    assert abs(fitted.platform_mass - TRUTH.platform_mass) / TRUTH.platform_mass < 0.005
    assert "validation on" in text
    replay = next(line for line in text.splitlines() if line.startswith("closed-loop replay"))
    rms = [float(v) for v in replay.split("RMS ")[1].split(" mrad")[0].split(", ")]
    assert max(rms) < 3.0, replay  # the held-out angles, within what the sensing and the chattering leave
    rows = {line.split()[0]: float(line.split()[-1]) for line in text.splitlines()
            if len(line.split()) == 5 and line.split()[0] in ("fitted", "prior")}  # the validation table
    assert rows["fitted"] < 0.1 * rows["prior"]  # the paper's robot misses the payload and the friction
    assert Problem(scenarios=(2,), params=fitted).params == fitted


BAD = {  # case -> (CSV text, what the line must name)
    "missing column": ("t,theta1,theta2,theta3,tau1,tau2\n0,0,0,0,0,0\n", "'tau3'"),
    "too short": ("t,theta1,theta2,theta3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n0.001,0,0,0,0,0,0\n", "s of log"),
    "NaN": ("t,theta1,theta2,theta3,tau1,tau2,tau3\n" + "".join(f"{k / 1000},0,0,{'nan' if k == 7 else 0},0,0,0\n"
                                                               for k in range(1500)), "row 9"),
    "a blank line": ("t,theta1,theta2,theta3,tau1,tau2,tau3\n0,0,0,0,0,0,0\n\n" + "".join(
        f"{k / 1000},0,0,0,0,0,0\n" for k in range(2, 1500)), "row 3"),
    "t not increasing": ("t,theta1,theta2,theta3,tau1,tau2,tau3\n" + "".join(
        f"{(k if k != 5 else 3) / 1000},0,0,0,0,0,0\n" for k in range(1500)), "row 7"),
    "no excitation": ("t,theta1,theta2,theta3,tau1,tau2,tau3\n" + "".join(
        f"{k / 1000},0.3,0.3,0.3,1,1,1\n" for k in range(3000)), "no excitation"),
}


@pytest.mark.parametrize("argv, named", [(["--bootstrap", "1", "--scenario", "4"], "K >= 2"),
                                         (["--bootstrap", "3"], "--scenario")])
def test_a_bootstrap_needs_two_logs_and_the_loop_that_ran(tmp_path, capsys, argv, named):
    (tmp_path / "log.csv").write_text(BAD["no excitation"][0])
    rc = run_cli(identify.main, ["--log", str(tmp_path / "log.csv"), "--out", str(tmp_path / "r.yaml"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and named in err, err
    assert not (tmp_path / "r.yaml").exists()


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_log_exits_2_with_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys, case):
    text, named = BAD[case]
    (tmp_path / "log.csv").write_text(text)
    monkeypatch.chdir(tmp_path)
    rc = run_cli(identify.main, ["--log", "log.csv", "--out", "robot.yaml"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and named in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]


def test_a_replay_on_a_true_plant_keeps_the_yamls_model_and_names_a_per_joint_change(tmp_path, capsys):
    """--plant: the law keeps the model it was tuned with; --params against a YAML whose model has per-joint friction
    is a note, not a crash."""
    from controllers import get_controller
    from studies import simulate as sim_cmd
    from tuning.gains_io import GainsFile

    fitted = TRUTH.replace(viscous=[0.05, 0.06, 0.07], I_ly=1.5 * TRUTH.I_ly)  # the law models masses, not friction
    g = tmp_path / "g.yaml"
    GainsFile("bsmc", get_controller("bsmc").default_gains(), {"scenarios": [2]}, fitted).write(g)
    TRUTH.to_yaml(tmp_path / "truth.yaml")
    common = ["--gains", str(g), "--scenario", "2", "--duration", "2"]
    assert run_cli(sim_cmd.main, [*common, "--plant", str(tmp_path / "truth.yaml")]) == 0
    on_truth = capsys.readouterr().out
    assert run_cli(sim_cmd.main, [*common, "--params", str(tmp_path / "truth.yaml")]) == 0
    cap = capsys.readouterr()
    assert "viscous=0.05,0.06,0.07" in cap.err  # the note names what the YAML's model had
    # --plant truth with the YAML's model differs from truth as both plant and model
    assert on_truth.splitlines()[2] != cap.out.splitlines()[2]


def test_columns_maps_other_names(tmp_path):
    (tmp_path / "log.csv").write_text("time,q1,q2,q3,u1,u2,u3\n" + "".join(
        f"{k / 1000},{0.3 + 0.1 * np.sin(k / 300)},0.3,0.3,1,1,1\n" for k in range(1200)))
    cols = identify.parse_columns("t=time,theta1=q1,theta2=q2,theta3=q3,tau1=u1,tau2=u2,tau3=u3")
    log = identify.read_log(tmp_path / "log.csv", cols)
    assert log.theta.shape == (1200, 3) and log.theta[300, 0] == pytest.approx(0.3 + 0.1 * np.sin(1.0))
