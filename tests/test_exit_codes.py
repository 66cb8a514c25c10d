"""Exit codes that mean what they say, signal handlers that end with the search, and edge cases of the metrics."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from optuna.trial import TrialState

from controllers.results import convergence_time
from tuning import search
from tuning.cli import run_cli
from tuning.problem import Problem
from tuning.search import SearchConfig, run_search


def test_run_search_restores_the_signal_handlers(tmp_path):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    run_search(SearchConfig(Problem(scenarios=(1,), controller="pd"), trials=2, storage=f"journal:{tmp_path / 'j.log'}",
                            export=str(tmp_path / "g.yaml"), summary=False, progress=False), log=lambda _: None)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_failure_at_run_time_is_exit_1_not_bad_input(tmp_path, monkeypatch, capsys):
    """A full disk while exporting is not the user's bad input: exit 1, one line naming the error's type."""
    def full_disk(*a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("tuning.gains_io.write_text_atomic", full_disk)
    rc = run_cli(search.main, ["--scenario", "1", "--controller", "pd", "--trials", "2", "--storage",
                               f"journal:{tmp_path / 'j.log'}", "--export", str(tmp_path / "g.yaml"), "--no-summary"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "OSError" in err and "No space left" in err and "Traceback" not in err


def test_ctrl_c_stops_the_whole_fair_comparison(tmp_path, cli_env):
    """The first search's Ctrl-C handling ends with it; a Ctrl-C must still stop the whole command, exit 1."""
    p = subprocess.Popen([sys.executable, "-m", "studies.fair", "--controllers", "pd", "bsp", "--scenarios", "1",
                          "--trials", "100000", "--seeds", "1", "2", "--max-torque", "500", "--storage",
                          f"journal:{tmp_path / 'f.log'}", "--out", str(tmp_path / "out")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=cli_env, cwd=tmp_path)
    try:
        # the first search's handlers are installed before its first trial: wait for a trial in the storage
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None and not trials_in(tmp_path / "f.log"):
            time.sleep(0.1)
        assert p.poll() is None, p.communicate()[1]
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1, err
    assert "interrupted during pd, seed 1: stopping" in err and "== bsp" not in out
    assert "Traceback" not in err


def trials_in(log) -> int:
    """Trials started so far in the journal, over all its studies (0 while it does not exist); the enqueued
    baseline waits before the search's handlers are set, so WAITING ones do not count."""
    import optuna

    from tuning.storage import open_storage

    if not log.exists():
        return 0
    try:
        storage = open_storage(f"journal:{log}", create=False)
        started = (TrialState.RUNNING, TrialState.COMPLETE, TrialState.FAIL)
        return sum(len(optuna.load_study(study_name=n, storage=storage).get_trials(deepcopy=False, states=started))
                   for n in optuna.get_all_study_names(storage))
    except Exception:  # a study being created
        return 0


def test_convergence_time_treats_nan_as_outside_the_band():
    t = np.linspace(0.0, 1.0, 11)
    e = np.zeros(11)
    e[7] = np.nan  # a failed sample late in the run is not "converged"
    assert convergence_time(t, e) == pytest.approx(0.8)
    e[-1] = np.nan
    assert np.isnan(convergence_time(t, e))


def test_a_reading_command_creates_no_storage(tmp_path, monkeypatch, capsys):
    from studies import compare

    monkeypatch.chdir(tmp_path)
    rc = run_cli(compare.main, ["--storage", "runs/nope.log", "--all-studies", "--controllers", "pd", "--scenarios",
                                "1", "--duration", "0.5", "--out", "o"])
    err = capsys.readouterr().err
    assert rc == 2 and "does not exist" in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []
