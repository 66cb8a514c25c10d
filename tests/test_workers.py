"""Parallel workers on one study: exact totals and crash safety, on the journal file and PostgreSQL.

The PostgreSQL tests need a server: .ci/run starts one and sets DELTA_TEST_POSTGRES.
Without it they are skipped with that message.
"""

import os
import signal
import socket
import subprocess
import sys
import time
import uuid

import optuna
import pytest
from optuna.trial import TrialState

from tuning.gains_io import load_gains
from tuning.storage import open_storage
from tuning.workers import reap_stale

PG = os.environ.get("DELTA_TEST_POSTGRES")
needs_pg = pytest.mark.skipif(not PG, reason="DELTA_TEST_POSTGRES is not set: no PostgreSQL server to test against")

# The two reasons tuning.workers.reap_stale gives a dead worker's trial on the journal storage: a surviving
# worker's reaper (heartbeat older than --grace), or the exiting command (the trial of its own run still RUNNING).
EXIT_REASON = "its worker exited before finishing it"


def heartbeat_reason(grace: float, pid: int, host: str | None = None) -> str:
    return f"no heartbeat for {grace:g} s from {host or socket.gethostname()}:{pid}"


def trials(url, study):
    return optuna.load_study(study_name=study, storage=open_storage(url)).get_trials(deepcopy=False)


def search(args, env, cwd, **kw):
    # its own session: the cleanup can kill the command with its workers (see `stop_all`)
    return subprocess.Popen([sys.executable, "-m", "tuning.search", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd, start_new_session=True, **kw)


def stop_all(p):
    """Kill whatever is left of the command and its workers (one process group: after a failed
    assertion or a timeout they must not keep running), and collect its output."""
    try:
        os.killpg(p.pid, signal.SIGKILL)  # Linux reuses no pid still in use as a group id
    except ProcessLookupError:  # the normal case: all of them have exited
        pass
    if p.stdout and not p.stdout.closed:
        p.communicate()


def check_trials(url, study, export, n=None, parent=None, workers=2):
    """Contiguous numbers (exactly n when given), none left RUNNING, every trial run by a worker process (with
    parent: not by the command itself, which runs only the slots of a worker that died), an export that matches.
    How the trials split between the workers is the scheduler's business: not checked."""
    ts = trials(url, study)
    if n is not None:
        assert len(ts) == n
    assert sorted(t.number for t in ts) == list(range(len(ts)))
    assert all(t.state in (TrialState.COMPLETE, TrialState.FAIL) for t in ts), \
        [(t.number, t.state) for t in ts if t.state not in (TrialState.COMPLETE, TrialState.FAIL)]
    pids = {t.user_attrs.get("pid") for t in ts}
    assert None not in pids and 1 <= len(pids - {parent}) <= workers, pids
    if parent is not None:
        assert parent not in pids, "the command ran trials itself although no worker died"
    assert load_gains(export).tuned["trials_complete"] == sum(t.state == TrialState.COMPLETE for t in ts)
    return ts


def run_exact(url, tmp_path, env, workers, n=40):
    study = f"w{uuid.uuid4().hex[:8]}"
    export = tmp_path / f"{study}.yaml"
    p = search(["--scenario", "1", "--controller", "pd", "--trials", str(n), "--workers", str(workers),
                "--storage", url, "--study", study, "--export", str(export), "--no-summary"], env, tmp_path)
    try:
        out, err = p.communicate(timeout=600)  # a hang fails here, with the output (not a speed bound)
    finally:
        stop_all(p)
    assert p.returncode == 0, err
    check_trials(url, study, export, n, parent=p.pid, workers=workers)


def sigkill_in_trial(url, study, p):
    """SIGSTOP one worker of `p` and SIGKILL it only while it holds a RUNNING trial; (its pid, that trial)."""
    victim = None
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None:
        time.sleep(0.2)
        try:
            ts = trials(url, study)
        except KeyError:  # the study is not created yet
            continue
        pids = {t.user_attrs.get("pid") for t in ts} - {None, p.pid}
        if len(ts) < 10 or not pids:
            continue
        victim = victim or min(pids)
        try:
            os.kill(victim, signal.SIGSTOP)  # freeze it, then kill it only while it holds a running trial
        except ProcessLookupError:  # it has exited (the command is ending): nothing to catch
            break
        running = [t for t in trials(url, study) if t.state == TrialState.RUNNING and t.user_attrs.get("pid") == victim]
        if running:
            os.kill(victim, signal.SIGKILL)
            return victim, running[0].number
        os.kill(victim, signal.SIGCONT)
    if p.poll() is not None:
        pytest.fail(f"the command exited (rc {p.returncode}) before a worker was caught inside a trial:\n"
                    f"{p.communicate()[1]}")
    pytest.fail("never caught a worker inside a trial")


# Heartbeat every 0.5 s, dead after 4 s without one: short, so that the tests that wait for the reaper wait
# little, and 8 missed beats, so that a loaded machine does not reap a live trial. If it did, the design
# copes (the worker is told, says so, goes on) and nothing below assumes it cannot happen.
HEARTBEAT, GRACE = 0.5, 4


def sigkill_args(url, study, export, n, *extra):
    return ["--scenario", "1", "2", "--controller", "bsmc", "--trials", str(n), "--workers", "2",
            "--heartbeat", str(HEARTBEAT), "--grace", str(GRACE), "--storage", url, "--study", study,
            "--export", str(export), "--no-summary", *extra]


def run_sigkill(url, tmp_path, env, n=60):
    """Kill a worker inside a trial; the command still runs exactly n trials and leaves none RUNNING.

    Who marks the killed trial FAIL is a race the design allows: the surviving worker's
    reaper once its heartbeat is older than --grace, or, when the survivor has used up the
    remaining trials first, the exiting command. The reason must be one of those two, exactly,
    on the journal and on PostgreSQL alike (the tool's own heartbeat on every shared storage).
    """
    study = f"k{uuid.uuid4().hex[:8]}"
    export = tmp_path / f"{study}.yaml"
    p = search(sigkill_args(url, study, export, n), env, tmp_path)
    try:
        victim, victim_trial = sigkill_in_trial(url, study, p)
        out, err = p.communicate(timeout=600)  # a hang fails here, with the output (not a speed bound)
    finally:
        stop_all(p)
    assert p.returncode == 0, err
    ts = check_trials(url, study, export, n)
    killed = next(t for t in ts if t.number == victim_trial)
    assert killed.state == TrialState.FAIL
    assert killed.user_attrs.get("fail_reason") in (heartbeat_reason(GRACE, victim), EXIT_REASON), killed.user_attrs
    assert not [t for t in ts if t.state == TrialState.RUNNING]


def test_two_workers_exact_total_journal(tmp_path, cli_env):
    run_exact(f"journal:{tmp_path / 'j.log'}", tmp_path, cli_env, 2)


def test_sigkill_worker_journal_exact_total(tmp_path, cli_env):
    run_sigkill(f"journal:{tmp_path / 'j.log'}", tmp_path, cli_env)


def test_sigkill_worker_journal_heartbeat(tmp_path, cli_env):
    """The heartbeat path on purpose: the command has trials left for as long as the test runs, so only
    the surviving worker's reaper can mark the killed trial FAIL (the command reaps its own run only
    after its workers have exited). Then a SIGINT stops the command: rc 1 and no trial left RUNNING."""
    url = f"journal:{tmp_path / 'j.log'}"
    study = f"h{uuid.uuid4().hex[:8]}"
    export = tmp_path / f"{study}.yaml"
    p = search(sigkill_args(url, study, export, 1_000_000, "--timeout", "300"), env=cli_env, cwd=tmp_path)
    try:
        victim, victim_trial = sigkill_in_trial(url, study, p)
        deadline = time.time() + 60
        killed = None
        while time.time() < deadline and p.poll() is None:
            killed = next(t for t in trials(url, study) if t.number == victim_trial)
            if killed.state != TrialState.RUNNING:
                break
            time.sleep(0.2)
        assert p.poll() is None, "the command ended before the killed trial was reaped"
        assert killed is not None and killed.state == TrialState.FAIL, "the killed trial was not reaped within 60 s"
        assert killed.user_attrs.get("fail_reason") == heartbeat_reason(GRACE, victim), killed.user_attrs
        os.kill(p.pid, signal.SIGINT)  # the parent only: it halts the workers after their running trial
        out, err = p.communicate(timeout=120)
    finally:
        stop_all(p)
    assert p.returncode == 1, err  # an interrupted run (tuning.search.report)
    assert "stopped on request" in err, err
    ts = check_trials(url, study, export)
    assert not [t for t in ts if t.state == TrialState.RUNNING]
    killed = next(t for t in ts if t.number == victim_trial)
    assert killed.state == TrialState.FAIL and killed.user_attrs.get("fail_reason") == heartbeat_reason(GRACE, victim)


def running_trial(study, **attrs):
    trial = study.ask()
    for k, v in attrs.items():
        trial.set_user_attr(k, v)
    return trial.number


def states(study):
    return {t.number: (t.state, t.user_attrs.get("fail_reason")) for t in study.get_trials(deepcopy=False)}


@pytest.fixture
def journal(tmp_path):
    storage = open_storage(f"journal:{tmp_path / 'j.log'}")
    return optuna.create_study(study_name="reap", storage=storage), storage


def test_reap_stale_exiting_run_fails_its_own_running_trials(journal):
    """The exit path on purpose: with run_id, the run's RUNNING trials fail even with a fresh heartbeat;
    another run's live trial is left alone."""
    study, storage = journal
    now = time.time()
    mine = running_trial(study, run_id="run-x", host="h", pid=11, heartbeat=now)
    other = running_trial(study, run_id="run-y", host="h", pid=12, heartbeat=now)
    assert reap_stale(study, storage, grace=1000, run_id="run-x") == 1
    assert states(study) == {mine: (TrialState.FAIL, EXIT_REASON), other: (TrialState.RUNNING, None)}


def test_reap_stale_fails_trials_without_a_recent_heartbeat(journal):
    """The heartbeat path on purpose: without run_id, only a heartbeat older than grace counts as dead."""
    study, storage = journal
    stale = running_trial(study, run_id="run-x", host="h", pid=21, heartbeat=time.time() - 100)
    live = running_trial(study, run_id="run-x", host="h", pid=22, heartbeat=time.time())
    assert reap_stale(study, storage, grace=10) == 1
    assert states(study) == {stale: (TrialState.FAIL, heartbeat_reason(10, 21, "h")),
                             live: (TrialState.RUNNING, None)}
    assert reap_stale(study, storage, grace=10) == 0  # a FAIL trial is not reaped twice


def test_reap_stale_judges_a_trial_without_heartbeat_by_its_storage(journal, tmp_path):
    """A RUNNING trial with no `heartbeat` attribute (asked, not beaten yet): on the journal it counts as dead once
    it is older than grace; so it does on an RDB storage when this tool's run asked for it (its `run_id`), while
    an RDB trial without a run id, an earlier version's that beat through Optuna's own heartbeat table, is left
    alone. (The check once looked at the study's internal storage, which Optuna wraps in a cache, and took the
    RDB trial for a journal one.)"""
    study, storage = journal
    j = running_trial(study, run_id="run-x", host="h", pid=31)
    rdb = open_storage(f"sqlite:///{tmp_path / 'r.db'}")
    rstudy = optuna.create_study(study_name="reap", storage=rdb)
    old = running_trial(rstudy, host="h", pid=32)
    mine = running_trial(rstudy, run_id="run-x", host="h", pid=33)
    time.sleep(0.05)  # older than the grace of 0.01 s below (a lower bound on age, not a speed bound)
    assert reap_stale(study, storage, grace=0.01) == 1
    assert states(study) == {j: (TrialState.FAIL, heartbeat_reason(0.01, 31, "h"))}
    assert reap_stale(rstudy, rdb, grace=0.01) == 1
    assert states(rstudy) == {old: (TrialState.RUNNING, None), mine: (TrialState.FAIL, heartbeat_reason(0.01, 33, "h"))}


@needs_pg
@pytest.mark.parametrize("workers", [2, 3])
def test_workers_exact_total_postgres(tmp_path, cli_env, workers):
    run_exact(PG, tmp_path, cli_env, workers, n=20)  # each trial writes about 35 records to the server


@needs_pg
def test_sigkill_worker_postgres_heartbeat(tmp_path, cli_env):
    run_sigkill(PG, tmp_path, cli_env, n=30)  # each trial writes about 35 records to the server


def test_derived_seeds_differ_per_worker_and_are_the_same_in_every_process(cli_env):
    """Each of (seed, trials so far, worker) changes the sampler seed; and another process, with another hash
    seed, derives the same numbers (a seed built on hash() or on process state would not)."""
    from tuning.study import derived_seed

    keys = [(7, 10, w) for w in range(4)] + [(8, 10, 0), (7, 11, 0)]
    mine = [derived_seed(*k) for k in keys]
    assert len(set(mine)) == len(keys) and all(isinstance(v, int) for v in mine)
    assert derived_seed(None, 10, 1) is None
    code = f"from tuning.study import derived_seed; print([derived_seed(*k) for k in {keys!r}])"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**cli_env, "PYTHONHASHSEED": "12345"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(mine)


def stop_in_trial(url, study, p):
    """SIGSTOP one worker of `p` while it holds a RUNNING trial and leave it stopped; (its pid, that trial)."""
    deadline = time.time() + 120
    victim = None
    while time.time() < deadline and p.poll() is None:
        time.sleep(0.2)
        try:
            ts = trials(url, study)
        except KeyError:
            continue
        pids = {t.user_attrs.get("pid") for t in ts} - {None, p.pid}
        if len(ts) < 10 or not pids:
            continue
        victim = victim or min(pids)
        os.kill(victim, signal.SIGSTOP)
        running = [t for t in trials(url, study) if t.state == TrialState.RUNNING and t.user_attrs.get("pid") == victim]
        if running and not journal_locked(url):  # stopped inside a write, it would block every writer
            return victim, running[0].number
        os.kill(victim, signal.SIGCONT)
    pytest.fail("never caught a worker inside a trial")


def journal_locked(url):
    """Whether some process holds the journal's write lock (Optuna's `<log>.lock` symlink or the tool's flock)."""
    import fcntl

    log = url.removeprefix("journal:")
    if os.path.lexists(log + ".lock"):
        return True
    if not os.path.exists(log + ".flock"):
        return False
    with open(log + ".flock", "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False


def test_a_suspended_worker_whose_trial_was_reaped_goes_on(tmp_path, cli_env):
    """A worker stopped longer than --grace (SIGSTOP, a laptop lid) comes back to find its trial marked FAIL by
    the other worker: Optuna then refuses its tell. It must say so and go on: the test waits (on the storage) for
    a later trial the worker completes, then stops the command, which leaves no trial RUNNING. The command has
    trials left all along (a million, with --timeout as a guard), so that going on does not depend on how many
    trials the other worker ran meanwhile."""
    url = f"journal:{tmp_path / 'j.log'}"
    study, export = "reaped", tmp_path / "g.yaml"
    p = search(sigkill_args(url, study, export, 1_000_000, "--scenario", "1", "--timeout", "300"), cli_env, tmp_path)
    try:
        victim, number = stop_in_trial(url, study, p)
        deadline = time.time() + 60
        while time.time() < deadline:  # wait on the state: the survivor's reaper marks it FAIL
            t = next(t for t in trials(url, study) if t.number == number)
            if t.state == TrialState.FAIL:
                break
            time.sleep(0.2)
        assert t.state == TrialState.FAIL and t.user_attrs["fail_reason"] == heartbeat_reason(GRACE, victim)
        os.kill(victim, signal.SIGCONT)

        def went_on():
            return [u for u in trials(url, study) if u.user_attrs.get("pid") == victim and u.number > number
                    and u.state == TrialState.COMPLETE]

        deadline = time.time() + 120
        while time.time() < deadline and p.poll() is None and not went_on():
            time.sleep(0.2)
        if not went_on():
            os.killpg(p.pid, signal.SIGKILL)
            err = "\n".join(ln for ln in p.communicate()[1].replace("\r", "\n").splitlines() if "trial/s" not in ln)
            pytest.fail(f"the worker did not go on after its trial was reaped:\n{err[-3000:]}")
        os.kill(p.pid, signal.SIGINT)  # the parent only: it halts the workers after their running trial
        out, err = p.communicate(timeout=120)
    finally:
        stop_all(p)
    assert p.returncode == 1 and "stopped on request" in err, err  # an interrupted run
    assert f"trial {number} (pid {victim}) was marked FAIL by another worker" in err
    check_trials(url, study, export)


def test_workers_fork_only_on_linux_without_other_threads(monkeypatch):
    import threading

    from tuning import workers

    monkeypatch.setattr(workers.sys, "platform", "linux")
    assert workers.start_method() == "fork"
    monkeypatch.setattr(workers.sys, "platform", "darwin")
    assert workers.start_method() == "spawn"
    monkeypatch.setattr(workers.sys, "platform", "linux")
    stop = threading.Event()
    th = threading.Thread(target=stop.wait)
    th.start()
    try:
        assert workers.start_method() == "spawn"  # a live thread's locks would be copied into the child
    finally:
        stop.set()
        th.join()


def test_a_trial_taken_but_never_labelled_is_reaped_after_the_label_wait_not_the_grace(journal, monkeypatch):
    """The enqueued baseline is taken by Optuna's ask, then labelled with its process in further writes; a taker
    killed in between leaves a RUNNING trial with no pid and no heartbeat, which nobody can beat for. It is
    reaped after LABEL_WAIT, not after --grace; a labelled trial still waits its grace."""
    import tuning.workers as wk

    study, storage = journal
    bare = running_trial(study)  # no labels at all
    labelled = running_trial(study, run_id="r", host="elsewhere", pid=1)
    monkeypatch.setattr(wk, "LABEL_WAIT", 0.01)
    time.sleep(0.05)  # older than the label wait (a lower bound on age, not a speed bound)
    assert reap_stale(study, storage, grace=600.0) == 1
    got = states(study)
    assert got[bare][0] == TrialState.FAIL and got[labelled] == (TrialState.RUNNING, None)
