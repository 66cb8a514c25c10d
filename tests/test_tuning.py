import signal
import subprocess
import sys
import time

import numpy as np
import optuna
import pandas as pd
import pytest
from optuna.trial import TrialState

from controllers import CONTROLLERS, BSMCGains, PDGains
from controllers.closed_loop import ClosedLoop, SimulationError
from studies.baselines.scipy_delta import NumpyDelta
from tuning.cli import run_cli as cli_main
from tuning.gains_io import GainsFile, GainsFileError, load_gains
from tuning.jointwise import JointwiseSampler
from tuning.objective import Objective, scenario_metrics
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


@pytest.mark.parametrize("jobs", [1, 2])
def test_failing_simulation_does_not_stop_the_study(tmp_path, monkeypatch, jobs):
    """Every second simulation of a process fails: trials 1, 3 and 5. With --jobs 2 the one helper (a fork with its
    own count) runs all six (the per-joint sampler's batches are drawn ahead, so this process only draws and
    writes), and its failures reach the trials with their reason as this process's would."""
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
                 "--export", str(tmp_path / "f.yaml"), "--no-summary", "--jobs", str(jobs)]) == 0
    ts = trials_of(url, "f")
    assert len(ts) == 6
    failed = [t.number for t in ts if t.state == TrialState.FAIL]
    assert failed == [1, 3, 5]
    assert all("injected" in ts[n].user_attrs["fail_reason"] for n in failed)


SAMPLER_CLASSES = {"joints": JointwiseSampler, "tpe": optuna.samplers.TPESampler,
                   "cmaes": optuna.samplers.CmaEsSampler, "random": optuna.samplers.RandomSampler,
                   "nsga2": optuna.samplers.NSGAIISampler}


@pytest.mark.parametrize("sampler", list(SAMPLER_CLASSES))
def test_every_sampler_runs(tmp_path, monkeypatch, sampler):
    """The study records the sampler asked for, and that is the sampler its trials were drawn with."""
    import tuning.workers as workers

    used = []
    real = workers.make_sampler
    monkeypatch.setattr(workers, "make_sampler", lambda *a, **kw: used.append(real(*a, **kw)) or used[-1])
    url = journal(tmp_path)
    assert main(["--scenario", "1", "--controller", "bsp", "--trials", "5", "--sampler", sampler, "--seed", "0",
                 "--storage", url, "--study", sampler, "--export", str(tmp_path / "g.yaml"), "--no-summary"]) == 0
    study = optuna.load_study(study_name=sampler, storage=open_storage(url))
    assert len(study.trials) == 5 and study.user_attrs["sampler"] == sampler
    assert used and all(type(s) is SAMPLER_CLASSES[sampler] for s in used), used


def test_two_scenarios_sum_and_multi_objective(tmp_path, capsys):
    url = journal(tmp_path)
    assert main(["--scenario", "1", "2", "--controller", "bsmc-lyap", "--trials", "3", "--storage", url,
                 "--study", "two", "--export", str(tmp_path / "two.yaml")]) == 0
    t = trials_of(url, "two")[0]
    assert t.value == pytest.approx(scenario_metrics(t, 1)["value"] + scenario_metrics(t, 2)["value"])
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


def cli(args) -> int:
    """tuning.search as `python -m tuning.search` runs it, in this process: the exit code, argparse's included."""
    try:
        return cli_main(main, args)
    except SystemExit as exc:
        return int(exc.code)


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
def test_bad_input_exits_2_and_creates_nothing(tmp_path, monkeypatch, capsys, args, needle):
    monkeypatch.chdir(tmp_path)
    assert cli(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert err.count("\n") == 1 or err.startswith("usage:"), err  # one line (argparse adds its usage line)
    assert list(tmp_path.iterdir()) == []


def test_bad_input_through_python_m_exits_2_and_creates_nothing(tmp_path, cli_env):
    """The `python -m tuning.search` path itself, once."""
    r = run_cli(["--scenario", "99"], cli_env, tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.count("\n") == 1 and "scenario 99 does not exist" in r.stderr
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


@pytest.fixture
def keep_signal_handlers():
    """tuning.search.main keeps its Ctrl-C handlers when it returns (a CLI ends there); a test in this process
    puts pytest's back."""
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in before.items():
        signal.signal(sig, handler)


def signal_at_draws(monkeypatch, plan: dict[int, int]):
    """Raise signal plan[n] in this process at the start of the n-th tracked run of a trial (1-based, counted
    over the whole command, its helper processes included), inside the simulation guard: the Ctrl-C lands at a
    known draw. A helper (which ignores the signals: the command decides) sends it to this process instead."""
    import multiprocessing as mp
    import os

    real = Objective._run
    calls = mp.get_context("fork").Value("i", 0)  # shared with the forked helpers
    me = os.getpid()

    def run(self, *a, **kw):
        with calls.get_lock():
            calls.value += 1
            n = calls.value
        if n in plan:
            if os.getpid() == me:
                signal.raise_signal(plan[n])
            else:
                os.kill(me, plan[n])
        return real(self, *a, **kw)

    monkeypatch.setattr(Objective, "_run", run)
    return calls


ROBUST_ARGS = ["--scenario", "1", "--controller", "pd", "--robust", "8", "--seed", "0", "--trials", "100000",
               "--no-summary"]


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_second_ctrl_c_aborts_the_running_trial_inside_a_draw(tmp_path, monkeypatch, capsys, keep_signal_handlers,
                                                                jobs):
    """First Ctrl-C at the 3rd draw: stop after the running trial; second at the 6th: abort it there. --jobs 1:
    trial 0 (8 draws, the baseline) is marked FAIL having completed 5 draws. --jobs 2: trials 0 and 1 run at once
    (in the two helpers, or here one after the other where there is no fork), both are aborted and marked FAIL.
    Nothing runs after the abort, nothing is exported, exit 1."""
    from tuning.batch import IN_HELPER, can_fork

    url = journal(tmp_path)
    signal_at_draws(monkeypatch, {3: signal.SIGINT, 6: signal.SIGINT})
    rc = main([*ROBUST_ARGS, "--jobs", str(jobs), "--storage", url, "--study", "abort",
               "--export", str(tmp_path / "a.yaml")])
    err = capsys.readouterr().err
    assert rc == 1 and "stopping after the running trial" in err and "aborted" in err, err
    ts = trials_of(url, "abort")
    assert [t.state for t in ts] == [TrialState.FAIL] * jobs  # nothing ran after the abort
    if jobs == 2 and can_fork():
        assert [t.user_attrs["fail_reason"] for t in ts] == [f"aborted by a second Ctrl-C (SIGINT): {IN_HELPER}"] * 2
    else:  # this process ran it: inside a draw, not after
        assert ts[0].user_attrs["draws"] == 8 and ts[0].user_attrs["draws_completed"] == 5
        assert ts[0].user_attrs["fail_reason"] == "aborted by a second Ctrl-C (SIGINT)"
    assert f"aborted: trial{'s 0, 1' if jobs == 2 else ' 0'} marked FAIL (aborted by a second Ctrl-C" in err, err
    assert not (tmp_path / "a.yaml").exists()  # no complete trial: nothing to export


@pytest.mark.parametrize("jobs", [1, 2])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_one_ctrl_c_or_sigterm_stops_after_the_running_trial(tmp_path, monkeypatch, capsys, keep_signal_handlers,
                                                            sig, jobs):
    """A signal at the 20th draw (8 a trial): with --jobs 1 in trial 2, which runs its 8 draws to the end; with
    --jobs 2 in the batch of trials 2 and 3, which both finish. No trial starts after, the best so far is
    exported, exit 1 (interrupted)."""
    url = journal(tmp_path)
    calls = signal_at_draws(monkeypatch, {20: sig})
    rc = main([*ROBUST_ARGS, "--jobs", str(jobs), "--storage", url, "--study", "stop",
               "--export", str(tmp_path / "s.yaml")])
    err = capsys.readouterr().err
    assert rc == 1 and "stopping after the running trial" in err and "stopped on request" in err, err
    assert "to finish the planned 100000 trials, run the same command with --total 100000" in err, err
    ts = trials_of(url, "stop")
    n = 4 if jobs == 2 else 3
    assert [t.state for t in ts] == [TrialState.COMPLETE] * n and calls.value == n * 8
    assert load_gains(tmp_path / "s.yaml").tuned["trials_complete"] == n


def test_sigterm_from_outside_stops_after_the_running_trial(tmp_path, cli_env):
    """The real signal from another process: every trial ends COMPLETE (the running one was finished, not aborted),
    none is left RUNNING, the best so far is exported, exit 1."""
    url = journal(tmp_path)
    args = ["--scenario", "1", "--controller", "pd", "--trials", "100000", "--storage", url, "--study", "term",
            "--export", str(tmp_path / "t.yaml"), "--no-summary"]
    p = subprocess.Popen([sys.executable, "-m", "tuning.search", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=cli_env, cwd=tmp_path)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None:  # the handlers are set before the first trial
            try:
                if len(trials_of(url, "term")) >= 3:
                    break
            except Exception:  # no journal or no study yet
                pass
            time.sleep(0.1)
        assert p.poll() is None, p.communicate()[1]
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1 and "Traceback" not in err, err
    assert "stopping after the running trial" in err and "stopped on request" in err, err
    ts = trials_of(url, "term")
    assert len(ts) >= 3 and all(t.state == TrialState.COMPLETE for t in ts), [t.state for t in ts]
    assert load_gains(tmp_path / "t.yaml").tuned["trials_complete"] == len(ts)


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
