import signal
import subprocess
import sys
import threading
import time

import numpy as np
import optuna
import pandas as pd
import pytest
from optuna.trial import TrialState

from controllers import CONTROLLERS, BSMCGains, PDGains
from controllers.closed_loop import ClosedLoop, SimulationError
from studies.baselines.scipy_delta import NumpyDelta
from tuning.gains_io import GainsFile, GainsFileError, load_gains
from tuning.search import main
from tuning.space import SPACES, check_defaults_inside
from tuning.storage import open_storage


def journal(tmp_path, name="j.log"):
    return f"journal:{tmp_path / name}"


def trials_of(url, study):
    return optuna.load_study(study_name=study, storage=open_storage(url)).get_trials(deepcopy=False)


def test_search_spaces_contain_the_defaults():
    check_defaults_inside()
    assert set(SPACES) == set(CONTROLLERS)  # every registered law can be tuned


def test_export_then_load_round_trips_exactly(tmp_path):
    g = BSMCGains(mu=(1.0 / 3, 4.0, 4.0), eta=(850.0, 150.0, 0.1 + 0.2), c1=(40, 5, 5), c2=(5, 0.7, 0.7))
    GainsFile("bsmc", g, {"scenarios": [2], "value": np.float64(0.5)}).write(tmp_path / "g.yaml")
    back = load_gains(tmp_path / "g.yaml", controller="bsmc")
    assert back.gains == g
    assert back.tuned["value"] == 0.5 and type(back.tuned["value"]) is float


@pytest.mark.parametrize(
    "text, needle",
    [
        ("controller: pd\ngains: {kp: [1, 2, 3], kd: [1, 2, 3]}\n", "not 'bsmc'"),
        ("controller: bsmc\ngains: {mu: [1, 2], eta: [1, 1, 1], c1: [1, 1, 1], c2: [1, 1, 1]}\n", "mu: expected 3"),
        ("controller: bsmc\ngains: {mu: [1, -2, 1]}\n", r"mu\[joint 2\]"),
        ("controller: bsmc\ngains: {muu: [1, 2, 1]}\n", "unknown gain 'muu'"),
        ("controller: bsmc\ngains: {}\nextra: 1\n", "unknown key 'extra'"),
        ("[1, 2", "not valid YAML"),
    ],
)
def test_loader_rejects_mismatch(tmp_path, text, needle):
    p = tmp_path / "g.yaml"
    p.write_text(text)
    with pytest.raises(GainsFileError, match=needle):
        load_gains(p, controller="bsmc")


def test_search_resumes_and_exports(tmp_path, capsys):
    url = journal(tmp_path)
    out = tmp_path / "g.yaml"
    args = ["--scenario", "2", "--trials", "4", "--seed", "3", "--storage", url, "--study", "s",
            "--export", str(out), "--no-summary"]
    assert main(args) == 0
    assert len(trials_of(url, "s")) == 4
    first = trials_of(url, "s")
    assert first[0].user_attrs.get("baseline") is True
    assert first[0].params == pytest.approx({f"{g}_{j + 1}": getattr(BSMCGains(), g)[j]
                                              for g in SPACES["bsmc"] for j in range(3)})
    assert main(args) == 0
    ts = trials_of(url, "s")
    assert len(ts) == 8 and [t.number for t in ts] == list(range(8))
    # the resumed sampler has another seed: no replayed parameters
    assert all(ts[i].params != ts[i + 4].params for i in range(1, 4))
    gf = load_gains(out, controller="bsmc")
    assert gf.tuned["trials_complete"] == 8 and gf.tuned["study"] == "s"
    feasible = [t for t in ts if t.state == TrialState.COMPLETE and max(t.constraints.values()) <= 0]
    best = min(feasible, key=lambda t: t.value)
    assert gf.tuned["trial"] == best.number
    assert gf.tuned["value"] == pytest.approx(best.value)


def test_failing_simulation_does_not_stop_the_study(tmp_path, monkeypatch):
    real = ClosedLoop.run
    calls = {"n": 0}

    def flaky(self, *a, **kw):
        if kw.get("dt") is None:
            calls["n"] += 1
            if calls["n"] % 2 == 0:
                raise SimulationError("IDAS failed (injected)")
        return real(self, *a, **kw)

    monkeypatch.setattr(ClosedLoop, "run", flaky)
    url = journal(tmp_path)
    assert main(["--scenario", "1", "--trials", "6", "--storage", url, "--study", "f", "--controller", "pd",
                 "--export", str(tmp_path / "f.yaml"), "--no-summary"]) == 0
    ts = trials_of(url, "f")
    assert len(ts) == 6
    failed = [t for t in ts if t.state == TrialState.FAIL]
    assert len(failed) == 3 and all("injected" in t.user_attrs["fail_reason"] for t in failed)


@pytest.mark.parametrize("sampler", ["tpe", "cmaes", "random", "nsga2"])
def test_every_sampler_runs(tmp_path, sampler):
    url = journal(tmp_path)
    assert main(["--scenario", "1", "--controller", "bsp", "--trials", "5", "--sampler", sampler, "--seed", "0",
                 "--storage", url, "--study", sampler, "--export", str(tmp_path / "g.yaml"), "--no-summary"]) == 0
    assert len(trials_of(url, sampler)) == 5


def test_two_scenarios_sum_and_multi_objective(tmp_path, capsys):
    url = journal(tmp_path)
    assert main(["--scenario", "1", "2", "--controller", "bsmc-lyap", "--trials", "3", "--storage", url,
                 "--study", "two", "--export", str(tmp_path / "two.yaml")]) == 0
    t = trials_of(url, "two")[0]
    assert t.value == pytest.approx(t.user_attrs["value_s1"] + t.user_attrs["value_s2"])
    out = capsys.readouterr().out
    assert "baseline" in out and "best" in out
    assert main(["--scenario", "1", "2", "--controller", "pd", "--trials", "4", "--multi-objective",
                 "--storage", url, "--study", "mo", "--export", str(tmp_path / "mo.yaml"), "--no-summary"]) == 0
    assert "Pareto front" in capsys.readouterr().out
    assert len(trials_of(url, "mo")[0].values) == 2


def test_torque_limit_makes_trials_infeasible(tmp_path):
    url = journal(tmp_path)
    assert main(["--scenario", "1", "--controller", "pd", "--trials", "3", "--max-torque", "5",
                 "--storage", url, "--study", "lim", "--export", str(tmp_path / "lim.yaml"), "--no-summary"]) == 1
    ts = trials_of(url, "lim")
    # PD from home asks for hundreds of N m: every trial breaks a 5 N m limit
    assert all(t.constraints and max(t.constraints.values()) > 0 for t in ts)
    assert not (tmp_path / "lim.yaml").exists()


def run_cli(args, env, cwd, **kw):
    return subprocess.run([sys.executable, "-m", "tuning.search", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300, **kw)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--scenario", "2", "--controller", "lqr"], "invalid choice"),
        (["--scenario", "99"], "scenario 99 does not exist"),
        (["--scenario", "2", "--trials", "-1"], "--trials"),
        (["--scenario", "2", "--trials", "0"], "no study"),
        (["--scenario", "2", "--require", "rms<0.1"], "--require"),
        (["--scenario", "2", "--require", "rms<=0.1parsec"], "unit"),
        (["--scenario", "2", "--require", "s3:rms<=1e-4"], "scenario 3"),
        (["--scenario", "2", "--require", "conv_4<=0.1"], "joint 4"),
        (["--scenario", "2", "--disturbance-scale", "nan"], "--disturbance-scale"),
        (["--scenario", "2", "--storage", "journal:/proc/nope/j.log"], "--storage"),
        (["--scenario", "2", "--sampler", "cmaes", "--multi-objective"], "single-objective"),
        (["--scenario", "2", "--storage", "redis://x"], "unsupported"),
    ],
)
def test_bad_input_exits_2_and_creates_nothing(tmp_path, cli_env, args, needle):
    r = run_cli(args, cli_env, tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_unreachable_storage_is_a_run_time_failure(tmp_path, cli_env):
    """A URL that parses but whose server cannot be reached is not bad input: exit 1, one line, nothing created."""
    r = run_cli(["--scenario", "2", "--storage", "postgresql://nobody@127.0.0.1:9/none"], cli_env, tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "--storage: cannot open" in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_sigint_leaves_a_clean_study_and_rerun_continues(tmp_path, cli_env):
    url = journal(tmp_path)
    args = ["--scenario", "1", "--controller", "pd", "--trials", "100000", "--storage", url, "--study", "sig",
            "--export", str(tmp_path / "sig.yaml"), "--no-summary"]
    p = subprocess.Popen([sys.executable, "-m", "tuning.search", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=cli_env, cwd=tmp_path)
    deadline = time.time() + 120
    n = 0
    while time.time() < deadline:
        time.sleep(0.5)
        try:
            n = len(trials_of(url, "sig"))
        except (KeyError, Exception):
            n = 0
        if n >= 10:
            break
    assert n >= 10, "the search did not start"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 1, err
    assert "Traceback" not in err
    ts = trials_of(url, "sig")
    assert not [t for t in ts if t.state == TrialState.RUNNING]
    assert (tmp_path / "sig.yaml").exists()
    n1 = len(ts)
    r = run_cli([*args[:5], "3", *args[6:]], cli_env, tmp_path)
    assert r.returncode == 0, r.stderr
    assert len(trials_of(url, "sig")) == n1 + 3


class Lines:
    """The lines a pipe delivers, each with its arrival time, read by a thread (no pipe fills up)."""

    def __init__(self, pipe):
        self.lines, self.cond = [], threading.Condition()
        threading.Thread(target=self._read, args=(pipe,), daemon=True).start()

    def _read(self, pipe):
        for line in pipe:
            with self.cond:
                self.lines.append((time.time(), line))
                self.cond.notify_all()
        with self.cond:
            self.lines.append((time.time(), None))  # end of the stream
            self.cond.notify_all()

    def wait_for(self, needle, timeout):
        """The arrival time of the first line containing needle; None on timeout or at the stream's end."""
        def found():
            hit = next(((t, line) for t, line in self.lines if line is None or needle in line), None)
            return hit and (hit[0] if hit[1] is not None else "ended")

        with self.cond:
            hit = self.cond.wait_for(found, timeout)
        return hit if isinstance(hit, float) else None

    def text(self):
        with self.cond:
            return "".join(line for _, line in self.lines if line is not None)


def wait_until(fn, timeout, what):
    """Poll a state (not a fixed sleep) until fn() is truthy; returns its value."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            v = fn()
        except Exception:  # the journal does not exist yet, or holds no study yet
            v = None
        if v:
            return v
        time.sleep(0.02)
    pytest.fail(f"timed out waiting for {what}")


def test_double_sigint_aborts_the_running_trial(tmp_path, cli_env):
    # A long trial: scenario 4 (1 kHz sampled loop) over 16 robust draws, ~0.1 s per 10-s draw, ~1.8 s in all.
    # The baseline before trial 0 runs the same 16 draws with dense output (and builds the loop): about twice
    # a trial's wall time, measured here from the log line before it to trial 0's start.
    url = journal(tmp_path)
    args = ["--scenario", "4", "--controller", "bsmc", "--robust", "16", "--seed", "0", "--trials", "100000",
            "--storage", url, "--study", "abort", "--export", str(tmp_path / "a.yaml"), "--no-summary"]
    env = {**cli_env, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "tuning.search", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    out, err = Lines(p.stdout), Lines(p.stderr)
    try:
        t_log = out.wait_for("study 'abort'", 120)  # printed just before the baseline runs
        assert t_log is not None, err.text()

        def trial0_simulating():
            ts = trials_of(url, "abort")
            return ts and ts[0].state == TrialState.RUNNING and "heartbeat" in ts[0].user_attrs and ts[0]

        t0 = wait_until(trial0_simulating, 120, "trial 0 to start").datetime_start.timestamp()
        baseline_wall = t0 - t_log  # s, >= one trial's simulations
        p.send_signal(signal.SIGINT)
        assert err.wait_for("stopping after the running trial", 30) is not None, err.text()
        assert trials_of(url, "abort")[0].state == TrialState.RUNNING, "trial 0 ended before the second Ctrl-C"
        t_second = time.time()
        p.send_signal(signal.SIGINT)
        p.wait(timeout=120)
        t_exit = time.time()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    stderr = err.text()
    assert p.returncode == 1 and "Traceback" not in stderr, stderr
    assert "aborted" in stderr, stderr
    ts = trials_of(url, "abort")
    assert len(ts) == 1, [t.state for t in ts]  # nothing ran after the abort
    assert ts[0].state == TrialState.FAIL, ts[0].state
    # Aborted within a draw, not after the 16 draws a trial takes (the dense baseline takes about twice that).
    # Timed from the second Ctrl-C, not from the trial's start: on a loaded machine the first Ctrl-C's line
    # can take seconds to appear, and that wait is not the abort's latency.
    latency = ts[0].datetime_complete.timestamp() - t_second
    assert latency < 0.25 * baseline_wall, (latency, baseline_wall)
    assert t_exit - t_second < 0.25 * baseline_wall + 1.0, (t_exit - t_second, baseline_wall)
    assert not (tmp_path / "a.yaml").exists()  # no complete trial: nothing to export


def test_gains_yaml_feeds_simulate(tmp_path, cli_env, loops):
    gains = PDGains(kp=(700.0, 500.0, 900.0), kd=(90.0, 70.0, 110.0))
    g = tmp_path / "pd.yaml"
    GainsFile("pd", gains, {"scenarios": [1]}).write(g)
    csv = tmp_path / "run.csv"
    r = subprocess.run([sys.executable, "-m", "studies.simulate", "--controller", "pd", "--gains", str(g),
                        "--duration", "1.5", "--dt", "0.01", "--csv", str(csv)],
                       capture_output=True, text=True, env=cli_env, timeout=120)
    assert r.returncode == 0, r.stderr
    df = pd.read_csv(csv)
    tau_cmd = df[["tau_cmd1", "tau_cmd2", "tau_cmd3"]].to_numpy()
    theta = df[["theta1", "theta2", "theta3"]].to_numpy()
    # t = 0, home at rest: tau = -Kp e1 + Kd theta_ref'(0) + gbar(theta0), from the NumPy model, per joint
    nd = NumpyDelta()
    th_ref, dth_ref, _ = nd.reference(0.0)
    gbar = nd.terms(theta[0], np.zeros(3))[2]
    expect0 = -np.array(gains.kp) * (theta[0] - th_ref) + np.array(gains.kd) * dth_ref + gbar
    np.testing.assert_allclose(tau_cmd[0], expect0, rtol=1e-8)
    # the whole run is the in-process run with these gains, not the one with the defaults
    ref = loops["pd"].run(gains, scenario=1, duration=1.5, dt=0.01)
    np.testing.assert_allclose(theta, ref.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(tau_cmd, ref.tau_cmd, rtol=1e-8, atol=1e-7)
    default = loops["pd"].run(scenario=1, duration=1.5, dt=0.01)
    assert np.max(np.abs(default.tau_cmd[0] - tau_cmd[0])) > 10.0
    assert np.max(np.abs(default.theta - theta)) > 1e-3
