"""The per-joint sampler (tuning/jointwise.py), the default of a single-objective search: what each joint's study
learns from, the one-write trial, and the one `metrics` attribute (with the studies of earlier versions)."""

import json
import shutil
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from tuning import Problem, tune
from tuning.cli import run_cli
from tuning.jointwise import JOINT_VALUES, JointwiseSampler, joint_of
from tuning.objective import scenario_metrics
from tuning.search import main
from tuning.storage import open_storage
from tuning.study import named_constraints

LEGACY = Path(__file__).parent / "data" / "journal_2026-12-17.log"


def _joint_violation(t, j: int) -> float:
    mine = [v for k, v in named_constraints(t).items() if k.endswith(f"_{j}")]
    over = [v for v in mine if v > 0]
    return sum(over) if over else max(mine)


@pytest.mark.parametrize("effort_weight", [0.0, 0.2])
def test_each_joint_learns_its_own_gains_share_and_requirements(effort_weight):
    """Every complete trial reaches joint j's study as: the gains `<gain>_j`, the joint's share of the value (the
    shares add up to the value, the effort term included), and one constraint that TPE reads as the joint's own
    requirements (the sum of their violations; none when they are met)."""
    res = tune(Problem(controller="bsp", scenarios=(1,), effort_weight=effort_weight), n_trials=14, seed=3,
               verdict=False, jobs=2)
    sampler = res.study.sampler
    assert isinstance(sampler, JointwiseSampler)
    done = [t for t in res.study.trials if t.state == TrialState.COMPLETE]
    assert len(done) == 14
    for t in done:
        assert sum(t.user_attrs[JOINT_VALUES]) == pytest.approx(t.value, rel=1e-12)
    for j in (1, 2, 3):
        sub = [s for s in sampler._joint_study(j).study().trials if s.state == TrialState.COMPLETE]
        fed = done[:len(sub)]  # what had finished before the last draw, in trial order
        # the last batch (12, 13) was drawn while (10, 11) ran: from trials 0-9
        assert len(sub) == 10
        for s, t in zip(sub, fed, strict=True):
            assert s.params == {joint_of(n)[0]: v for n, v in t.params.items() if joint_of(n)[1] == j}
            assert s.value == t.user_attrs[JOINT_VALUES][j - 1]
            v = _joint_violation(t, j)  # feasible: no constraint, which TPE reads the same
            assert s.constraints == ({"violation": pytest.approx(v, rel=1e-12)} if v > 0 else {})


def test_the_draw_is_what_the_trials_own_suggestions_would_get():
    """The one-write path (`draw`, then the trial is created with its gains) gives the gains the ask path gives:
    two samplers of one seed, one drawing, the other asked, on the same history."""
    res = tune(Problem(controller="pd", scenarios=(1,)), n_trials=12, seed=0, verdict=False)
    history = res.study.trials
    from tuning.space import distributions

    def study_with(sampler):
        st = optuna.create_study(sampler=sampler)
        for t in history:
            st.add_trial(t)
        return st

    drawn = JointwiseSampler(seed=9).draw(study_with(JointwiseSampler(seed=9)), distributions("pd"))
    asked = study_with(JointwiseSampler(seed=9)).ask(distributions("pd")).params
    assert drawn == asked and len(drawn) == 6


def test_a_trial_is_born_with_its_gains_in_one_storage_write(tmp_path):
    """On a shared storage every drawn trial's gains are in its creation record: no SET_TRIAL_PARAM records but
    the enqueued baseline's (taken by ask, which writes each parameter)."""
    log = tmp_path / "j.log"
    assert main(["--scenario", "1", "--controller", "pd", "--trials", "6", "--seed", "1", "--storage",
                 f"journal:{log}", "--export", str(tmp_path / "g.yaml"), "--no-summary"]) == 0
    ops = [json.loads(line) for line in log.read_text().splitlines()]
    created = [op for op in ops if op["op_code"] == 4]
    params = [op for op in ops if op["op_code"] == 5]
    assert len(created) == 6 and all(op["params"] for op in created[1:])  # 0: the baseline, enqueued
    assert len(params) == 6 and {op["trial_id"] for op in params} == {0}


def test_one_metrics_attribute_and_the_studies_of_earlier_versions(tmp_path, capsys):
    """A trial records its per-scenario metrics in one attribute; a trial of an earlier version (one attribute per
    metric and scenario) reads the same through scenario_metrics, and its study still exports."""
    res = tune(Problem(controller="pd", scenarios=(1, 2)), n_trials=2, seed=0, verdict=False)
    t = res.study.trials[1]
    assert not [k for k in t.user_attrs if k.endswith(("_s1", "_s2"))]
    for s in (1, 2):
        m = scenario_metrics(t, s)
        assert set(m) == {"cost", "value", "effort", "conv", "rms"} and len(m["rms"]) == 3
    assert scenario_metrics(t, 1)["value"] + scenario_metrics(t, 2)["value"] == pytest.approx(t.value)

    log = tmp_path / "old.log"
    shutil.copyfile(LEGACY, log)
    name = "pd-s1-ise"
    old = optuna.load_study(study_name=name, storage=open_storage(f"journal:{log}")).trials[1]
    assert scenario_metrics(old, 1) == {k: old.user_attrs[f"{k}_s1"] for k in ("cost", "value", "effort", "conv",
                                                                                "rms")}
    out = tmp_path / "old.yaml"
    assert main(["--scenario", "1", "--controller", "pd", "--seed", "1", "--trials", "0", "--storage",
                 f"journal:{log}", "--export", str(out), "--no-summary"]) == 0
    best = optuna.load_study(study_name=name, storage=open_storage(f"journal:{log}")).best_trial
    import yaml

    tuned = yaml.safe_load(out.read_text())["tuned"]
    assert tuned["trial"] == best.number and tuned["per_scenario"] == {1: best.user_attrs["value_s1"]}


def test_joints_is_single_objective_only(tmp_path, capsys):
    rc = run_cli(main, ["--scenario", "1", "2", "--controller", "pd", "--multi-objective", "--sampler", "joints",
                        "--trials", "2", "--storage", f"journal:{tmp_path / 'j.log'}", "--no-summary"])
    err = capsys.readouterr().err
    assert rc == 2 and "single-objective" in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- batches (tuning/batch.py)
def _trials(res):
    return [(t.number, t.state, t.params, t.values) for t in res.study.trials]


def test_the_same_trials_with_helpers_and_without(monkeypatch):
    """--jobs 2 draws the same trials whether a helper process evaluates them or this one does (no fork), for the
    per-joint sampler (drawn a batch ahead) and for plain TPE (drawn after each batch), and they are not the
    trials of --jobs 1."""
    import multiprocessing as mp
    import os

    import tuning.batch as batch
    from tuning.objective import Objective

    if not batch.can_fork():
        pytest.skip("no fork here: no helper to compare with")
    me, real, away = os.getpid(), Objective.evaluate, mp.get_context("fork").Value("i", 0)

    def evaluate(self, gains):
        if os.getpid() != me:
            with away.get_lock():
                away.value += 1
        return real(self, gains)

    monkeypatch.setattr(Objective, "evaluate", evaluate)
    problem = Problem(controller="pd", scenarios=(1,), duration=2.0)
    for sampler, helped_runs in (("joints", 16), ("tpe", 8)):  # joints: the helper runs all; tpe: every second
        away.value = 0
        helped = tune(problem, n_trials=16, seed=2, jobs=2, sampler=sampler, verdict=False)
        assert away.value == helped_runs, sampler
        with monkeypatch.context() as m:
            m.setattr(batch, "can_fork", lambda: False)
            alone = tune(problem, n_trials=16, seed=2, jobs=2, sampler=sampler, verdict=False)
        one = tune(problem, n_trials=16, seed=2, jobs=1, sampler=sampler, verdict=False)
        assert len(helped.study.trials) == 16
        assert _trials(helped) == _trials(alone), sampler
        assert _trials(helped) != _trials(one), sampler


def test_a_helper_that_dies_fails_its_trial_and_the_run_goes_on(monkeypatch):
    """The helper is killed in its third evaluation: that trial is FAIL with the reason, the others complete (the
    rest evaluated here), exit as usual."""
    import os
    import signal as sig

    from tuning.batch import HELPER_DIED, can_fork
    from tuning.objective import Objective

    if not can_fork():
        pytest.skip("no fork here: no helper to lose")
    me, real, calls = os.getpid(), Objective.evaluate, {"n": 0}

    def evaluate(self, gains):
        if os.getpid() != me:
            calls["n"] += 1  # the helper's own count (a forked copy)
            if calls["n"] == 3:
                os.kill(os.getpid(), sig.SIGKILL)
        return real(self, gains)

    monkeypatch.setattr(Objective, "evaluate", evaluate)
    res = tune(Problem(controller="pd", scenarios=(1,), duration=2.0), n_trials=10, seed=0, verdict=False)
    states = [t.state for t in res.study.trials]
    assert len(states) == 10 and states.count(TrialState.FAIL) == 1
    failed = next(t for t in res.study.trials if t.state == TrialState.FAIL)
    assert failed.number == 2 and failed.user_attrs["fail_reason"] == HELPER_DIED


def test_a_callback_that_stops_twice_in_a_batch_stops_it_does_not_abort():
    """study.stop() after each of the two trials of a batch: the run ends after the batch, as after one stop; a
    second request of one's own would be an abort (trials FAIL, no verdict)."""
    def cb(study, trial):
        if trial.number >= 2:
            study.stop()

    res = tune(Problem(controller="pd", scenarios=(1,), duration=2.0), n_trials=10, seed=1, callbacks=[cb])
    assert res.interrupted and not res.aborted and res.verdict_rows is not None
    assert [t.state for t in res.study.trials] == [TrialState.COMPLETE] * 4


def test_a_bug_in_a_helper_stops_the_run_with_its_error(monkeypatch, tmp_path):
    import os

    from tuning.batch import can_fork
    from tuning.objective import Objective

    if not can_fork():
        pytest.skip("no fork here: no helper")
    me = os.getpid()

    def evaluate(self, gains):
        if os.getpid() != me:
            raise ZeroDivisionError("a bug in the objective")
        raise AssertionError("this process evaluates nothing with the per-joint sampler and a helper")

    monkeypatch.setattr(Objective, "evaluate", evaluate)
    problem = Problem(controller="pd", scenarios=(1,), duration=2.0)
    with pytest.raises(ZeroDivisionError, match="a bug in the objective"):
        tune(problem, n_trials=6, seed=0, verdict=False, storage=f"journal:{tmp_path / 'j.log'}")
    url = f"journal:{tmp_path / 'j.log'}"
    ts = optuna.load_study(study_name=problem.study_name(), storage=open_storage(url)).trials
    assert ts and all(t.state == TrialState.FAIL for t in ts), [t.state for t in ts]  # none left RUNNING
    assert "ZeroDivisionError: a bug in the objective" in ts[0].user_attrs["fail_reason"]
