"""Parallel workers on one study: exact totals and crash safety, on the journal file and PostgreSQL.

The PostgreSQL tests need a server: .ci/run starts one and sets DELTA_TEST_POSTGRES.
Without it they are skipped with that message.
"""

import os
import signal
import subprocess
import sys
import time
import uuid

import optuna
import pytest
from optuna.trial import TrialState

from tuning.gains_io import load_gains
from tuning.storage import open_storage

PG = os.environ.get("DELTA_TEST_POSTGRES")
needs_pg = pytest.mark.skipif(not PG, reason="DELTA_TEST_POSTGRES is not set: no PostgreSQL server to test against")


def trials(url, study):
    return optuna.load_study(study_name=study, storage=open_storage(url)).get_trials(deepcopy=False)


def search(args, env, cwd, **kw):
    return subprocess.Popen([sys.executable, "-m", "tuning.search", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd, **kw)


def check_exact(url, study, n, export):
    ts = trials(url, study)
    assert len(ts) == n
    assert sorted(t.number for t in ts) == list(range(n))
    assert all(t.state in (TrialState.COMPLETE, TrialState.FAIL) for t in ts)
    assert len({t.user_attrs.get("pid") for t in ts}) >= 2  # the work was shared
    assert load_gains(export).tuned["trials_complete"] == sum(t.state == TrialState.COMPLETE for t in ts)
    return ts


def run_exact(url, tmp_path, env, workers):
    study = f"w{uuid.uuid4().hex[:8]}"
    export = tmp_path / f"{study}.yaml"
    p = search(["--scenario", "1", "--controller", "pd", "--trials", "40", "--workers", str(workers),
                "--storage", url, "--study", study, "--export", str(export), "--no-summary"], env, tmp_path)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    check_exact(url, study, 40, export)


def run_sigkill(url, tmp_path, env, reason_word):
    study = f"k{uuid.uuid4().hex[:8]}"
    export = tmp_path / f"{study}.yaml"
    n = 150
    p = search(["--scenario", "1", "2", "--controller", "bsmc", "--trials", str(n), "--workers", "2",
                "--heartbeat", "0.5", "--grace", "2", "--storage", url, "--study", study,
                "--export", str(export), "--no-summary"], env, tmp_path)
    victim, victim_trial = None, None
    deadline = time.time() + 120
    while time.time() < deadline and victim_trial is None:
        time.sleep(0.2)
        try:
            ts = trials(url, study)
        except KeyError:
            continue
        pids = {t.user_attrs.get("pid") for t in ts} - {None, p.pid}
        if len(ts) < 10 or not pids:
            continue
        victim = victim or min(pids)
        os.kill(victim, signal.SIGSTOP)  # freeze it, then kill it only while it holds a running trial
        running = [t for t in trials(url, study) if t.state == TrialState.RUNNING and t.user_attrs.get("pid") == victim]
        if running:
            victim_trial = running[0].number
            os.kill(victim, signal.SIGKILL)
        else:
            os.kill(victim, signal.SIGCONT)
    assert victim_trial is not None, "never caught the worker inside a trial"
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    ts = check_exact(url, study, n, export)
    killed = next(t for t in ts if t.number == victim_trial)
    assert killed.state == TrialState.FAIL
    if reason_word:
        assert reason_word in killed.user_attrs.get("fail_reason", ""), killed.user_attrs
    assert not [t for t in ts if t.state == TrialState.RUNNING]


def test_two_workers_exact_total_journal(tmp_path, cli_env):
    run_exact(f"journal:{tmp_path / 'j.log'}", tmp_path, cli_env, 2)


def test_sigkill_worker_journal_heartbeat(tmp_path, cli_env):
    run_sigkill(f"journal:{tmp_path / 'j.log'}", tmp_path, cli_env, "heartbeat")


@needs_pg
@pytest.mark.parametrize("workers", [2, 3])
def test_workers_exact_total_postgres(tmp_path, cli_env, workers):
    run_exact(PG, tmp_path, cli_env, workers)


@needs_pg
def test_sigkill_worker_postgres_heartbeat(tmp_path, cli_env):
    # Optuna's RDB heartbeat marks it FAIL (fail_stale_trials sets no reason of its own)
    run_sigkill(PG, tmp_path, cli_env, None)


def test_seeds_differ_per_worker():
    from tuning.study import derived_seed

    seeds = {derived_seed(7, 10, w) for w in range(4)}
    assert len(seeds) == 4 and derived_seed(7, 10, 0) == derived_seed(7, 10, 0)
    assert derived_seed(None, 10, 1) is None
