"""What the README promises about `python -m tuning.search`, each on a small search (scenario 1, PD):

1. gains the 1 ms verdict replay finds violating never take the asked name (`<export>.infeasible.yaml`,
   `meets_requirements: false`, exit 1), and a replay that fails skips the table;
2. `--timeout` ends a `--trials 100000` command by itself, with a clean study and an export;
3. `--seed` with one worker on a fresh study replays exactly;
4. two commands started at once on one new study: the trials add up and there is one baseline trial
   (journal and PostgreSQL; the PostgreSQL cases need DELTA_TEST_POSTGRES, which .ci/run sets).

The races of 4 are forced, not hoped for: the two commands are forked processes that meet at a barrier or
wait for each other's events in wrappers around Optuna's calls.
"""

import multiprocessing as mp
import os
import subprocess
import sys
import uuid
from collections import Counter

import optuna
import pytest
from optuna.trial import TrialState
from oracles import is_feasible

import tuning.job as tune_mod
from controllers import PDGains
from controllers.closed_loop import SimulationError
from tuning.gains_io import load_gains
from tuning.objective import scenario_metrics
from tuning.problem import Problem
from tuning.search import SearchConfig, main, run_search
from tuning.space import gains_to_params
from tuning.storage import open_storage

PG = os.environ.get("DELTA_TEST_POSTGRES")
needs_pg = pytest.mark.skipif(not PG, reason="DELTA_TEST_POSTGRES is not set: no PostgreSQL server to test against")
STORES = ["journal", pytest.param("postgres", marks=needs_pg)]
SMALL = ["--scenario", "1", "--controller", "pd"]
LIMIT = 120  # s: only a guard against a hang, never a speed bound


def journal(tmp_path, name="j.log"):
    return f"journal:{tmp_path / name}"


def storage_url(store, tmp_path):
    if store == "journal":
        return journal(tmp_path)
    # Optuna's tables first, before two commands open the database at once: two RDBStorages creating the
    # schema of an empty database together fail on PostgreSQL (a UniqueViolation in pg_type), a race of its own
    open_storage(PG).engine.dispose()  # no pooled connection for the forked commands to inherit
    return PG


def trials_of(url, study):
    return optuna.load_study(study_name=study, storage=open_storage(url)).get_trials(deepcopy=False)


def test_replay_violation_is_exported_as_infeasible_and_exits_1(tmp_path, monkeypatch, capsys):
    real = tune_mod.verdict_rows

    def one_violated(obj, gains, label="best"):
        rows = real(obj, gains, label)
        r = next(r for r in rows if r["metric"] == "rms" and r["joint"] == 2)
        r[label], r["verdict"] = 2 * r["bound"], "violated"  # what a replay at a tighter tolerance could find
        return rows

    monkeypatch.setattr(tune_mod, "verdict_rows", one_violated)
    url, out = journal(tmp_path), tmp_path / "g.yaml"
    rc = main([*SMALL, "--trials", "3", "--storage", url, "--study", "r", "--export", str(out)])
    printed = capsys.readouterr().out
    assert rc == 1, printed
    assert not out.exists()
    gf = load_gains(tmp_path / "g.infeasible.yaml", controller="pd")
    assert gf.tuned["meets_requirements"] is False
    # the disagreement path, not "no feasible trial": the tuner found the exported trial feasible
    t = next(t for t in trials_of(url, "r") if t.number == gf.tuned["trial"])
    assert t.state == TrialState.COMPLETE and is_feasible(t)
    assert [(r["metric"], r["joint"]) for r in gf.tuned["requirements"] if r["verdict"] == "violated"] == [("rms", 2)]
    assert f"the tuner's best (trial {t.number}) violates in the 1 ms replay: rms of joint 2 in scenario 1" in printed


def test_failed_replay_skips_the_table_and_exports_the_tuners_rows(tmp_path, monkeypatch, capsys):
    def fails(*a, **kw):
        raise SimulationError("IDAS failed (injected)")

    monkeypatch.setattr(tune_mod, "verdict_rows", fails)
    url, out = journal(tmp_path), tmp_path / "g.yaml"
    rc = main([*SMALL, "--trials", "3", "--storage", url, "--study", "f", "--export", str(out)])
    printed = capsys.readouterr().out
    assert "verdict table skipped: the replay failed (IDAS failed (injected))" in printed
    assert "verdict:" not in printed  # no table
    # What it does today: without a replay the tuner's own check decides, so the best feasible trial is
    # exported under the asked name, as meeting the requirements, with the tuner's rows, and the exit code is 0.
    assert rc == 0, printed
    assert out.exists() and not (tmp_path / "g.infeasible.yaml").exists()
    gf = load_gains(out, controller="pd")
    assert gf.tuned["meets_requirements"] is True
    t = next(t for t in trials_of(url, "f") if t.number == gf.tuned["trial"])
    rows = gf.tuned["requirements"]
    assert {r["source"] for r in rows} == {"tuner"}
    # scenario 1 with PD: a convergence and an RMS bound per joint, valued as the trial itself read them
    assert sorted((r["metric"], r["joint"]) for r in rows) == [(m, j) for m in ("conv", "rms") for j in (1, 2, 3)]
    for r in rows:
        assert r["value"] == pytest.approx(scenario_metrics(t, 1)[r["metric"]][r["joint"] - 1])


# ---------------------------------------------------------------- 2. --timeout, end to end
def test_timeout_ends_a_huge_trial_count_by_itself(tmp_path, cli_env):
    url, out = journal(tmp_path), tmp_path / "t.yaml"
    # a subprocess, so that a command which does not stop can be killed (by the limit) instead of hanging the suite
    try:
        r = subprocess.run([sys.executable, "-m", "tuning.search", *SMALL, "--trials", "100000", "--timeout", "3",
                            "--storage", url, "--study", "t", "--export", str(out)],
                           capture_output=True, text=True, env=cli_env, cwd=tmp_path, timeout=LIMIT)
    except subprocess.TimeoutExpired:
        pytest.fail(f"--timeout 3 did not end the command within {LIMIT} s")
    assert r.returncode == 0, r.stdout + r.stderr
    ts = trials_of(url, "t")
    assert 0 < len(ts) < 100000
    assert not [t.number for t in ts if t.state in (TrialState.RUNNING, TrialState.WAITING)]
    gf = load_gains(out, controller="pd")
    assert gf.tuned["trials_complete"] == sum(t.state == TrialState.COMPLETE for t in ts)


# ---------------------------------------------------------------- 3. --seed replays
def seeded_run(tmp_path, name, seed, n):
    url = journal(tmp_path, f"{name}.log")  # a fresh storage each
    assert main([*SMALL, "--trials", str(n), "--seed", str(seed), "--storage", url, "--study", "d",
                 "--export", str(tmp_path / f"{name}.yaml"), "--no-summary"]) == 0
    return [(t.number, t.state, t.params, t.values) for t in trials_of(url, "d")]


def test_same_seed_replays_the_same_trials(tmp_path, capsys):
    # the default (per-joint TPE, two at a time, each batch drawn while the one before runs): 16 trials, the
    # baseline and random start-up draws, then the last batches drawn by the joints' TPEs from 10-12 trials
    a, b, c = seeded_run(tmp_path, "a", 5, 16), seeded_run(tmp_path, "b", 5, 16), seeded_run(tmp_path, "c", 6, 3)
    assert len(a) == 16
    assert a == b  # same parameters, values and states in the same order
    assert a[0][2] == c[0][2]  # both start from the baseline,
    assert [t[2] for t in c[1:]] != [t[2] for t in a[1:3]]  # then another seed samples other gains


# ---------------------------------------------------------------- 4. two commands on one new study
# Two processes, as two commands are: forked, each has its own copy of the loops built here, and of the wrappers
# the test installs before the fork. (Two threads once corrupted each other's runs here: the JIT build changed
# the process's working folder; see the README's "Threads and processes".)
FORK = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
needs_fork = pytest.mark.skipif(FORK is None, reason="needs fork(): the commands inherit the test's wrappers")
ROLE = {"name": "test"}  # which command this process is: cmd0, cmd1 (set in each child)


def small_config(closed_loop, url, study, trials, export, **kw) -> SearchConfig:
    cfg = SearchConfig(Problem(scenarios=(1,), controller="pd", **kw), trials=trials, storage=url, study=study,
                       export=str(export), summary=False, progress=False)
    cfg.objective().baseline()  # builds the loops before the fork (shared_loop): the commands inherit them
    return cfg


def run_together(cfgs: list[SearchConfig], barrier=None) -> list[tuple]:
    """run_search for each config in its own forked process (cmd0, cmd1, ...), all at once. Per command:
    ("ok", trials it ran) or (exception class name, message); a failing command breaks `barrier`, so that
    the other does not wait for it."""
    out = FORK.SimpleQueue()

    def command(i: int) -> None:
        ROLE["name"] = f"cmd{i}"
        try:
            res = run_search(cfgs[i], log=lambda line: None)
            out.put((i, "ok", res.n_run))
        except BaseException as exc:  # handed to the test
            out.put((i, type(exc).__name__, str(exc)))
            if barrier is not None:
                barrier.abort()

    procs = [FORK.Process(target=command, args=(i,)) for i in range(len(cfgs))]
    for p in procs:
        p.start()
    for p in procs:
        p.join(LIMIT)
    alive = [p for p in procs if p.is_alive()]
    for p in alive:
        p.kill()
    assert not alive, f"a command did not end within {LIMIT} s"
    assert all(p.exitcode == 0 for p in procs), [p.exitcode for p in procs]
    results = {i: tuple(r) for i, *r in (out.get() for _ in procs)}
    return [results[i] for i in range(len(cfgs))]


def check_one_baseline(url, study, n):
    """n trials, numbered 0..n-1, none left RUNNING or WAITING, and exactly one baseline: the default gains, first."""
    ts = trials_of(url, study)
    assert [t.number for t in ts] == list(range(n))
    assert all(t.state in (TrialState.COMPLETE, TrialState.FAIL) for t in ts), [(t.number, t.state) for t in ts]
    base = [t for t in ts if t.user_attrs.get("baseline") is True]
    assert [t.number for t in base] == [0], [t.number for t in base]
    assert base[0].params == pytest.approx(gains_to_params("pd", PDGains()))
    return ts


@needs_fork
@pytest.mark.parametrize("store", STORES)
def test_two_first_commands_on_one_new_study(tmp_path, monkeypatch, closed_loop, store):
    url, name = storage_url(store, tmp_path), f"race-{uuid.uuid4().hex[:8]}"
    cfgs = [small_config(closed_loop, url, name, n, tmp_path / f"c{i}.yaml") for i, n in enumerate((3, 4))]
    real = tune_mod._create_study
    both_looked = FORK.Barrier(2, timeout=LIMIT)

    def create_once_both_looked(*a, **kw):
        both_looked.wait()  # both commands found no study, and neither has created it yet
        return real(*a, **kw)

    monkeypatch.setattr(tune_mod, "_create_study", create_once_both_looked)
    assert run_together(cfgs, both_looked) == [("ok", 3), ("ok", 4)]
    ts = check_one_baseline(url, name, 3 + 4)
    assert sorted(Counter(t.user_attrs["run_id"] for t in ts).values()) == [3, 4]  # each ran its own trials


@needs_fork
@pytest.mark.parametrize("store", STORES)
@pytest.mark.parametrize("cost", ["ise", "iae"])  # cmd0's objective, another one
def test_second_command_loading_before_the_config_is_recorded(tmp_path, monkeypatch, closed_loop, store, cost):
    """cmd1 loads the study cmd0 has just created and reads its attributes before cmd0 has recorded the
    config: it must still check the config (refused for another objective) and add no second baseline."""
    url, name = storage_url(store, tmp_path), f"late-{uuid.uuid4().hex[:8]}"
    cfgs = [small_config(closed_loop, url, name, 3, tmp_path / "c0.yaml"),
            small_config(closed_loop, url, name, 4, tmp_path / "c1.yaml", cost=cost)]
    created, cmd1_saw_no_config = FORK.Event(), FORK.Event()
    real_create, real_load = tune_mod._create_study, optuna.load_study
    real_attrs, real_set = optuna.Study.user_attrs.fget, optuna.Study.set_user_attr

    def create(*a, **kw):
        real_create(*a, **kw)
        created.set()

    def load(*a, **kw):
        if ROLE["name"] == "cmd1":
            assert created.wait(LIMIT), "cmd0 never created the study"
        return real_load(*a, **kw)

    def user_attrs(self):
        attrs = real_attrs(self)
        if ROLE["name"] == "cmd1" and "config" not in attrs:
            cmd1_saw_no_config.set()
        return attrs

    def set_user_attr(self, key, value):
        if key == "config":
            assert cmd1_saw_no_config.wait(LIMIT), "cmd1 never read the study before its config was recorded"
        return real_set(self, key, value)

    monkeypatch.setattr(tune_mod, "_create_study", create)
    monkeypatch.setattr(optuna, "load_study", load)
    monkeypatch.setattr(optuna.Study, "user_attrs", property(user_attrs))
    monkeypatch.setattr(optuna.Study, "set_user_attr", set_user_attr)
    first, second = run_together(cfgs)
    assert first == ("ok", 3)
    if cost == "ise":
        assert second == ("ok", 4)
        check_one_baseline(url, name, 3 + 4)
    else:
        kind, msg = second
        assert kind == "InputError" and "--study" in msg and "cost: 'ise' -> 'iae'" in msg, second
        check_one_baseline(url, name, 3)  # cmd1 added nothing
