"""tuning.search --refine: the smooth model's AD, the refinement's safeguards, and its flags."""

import datetime
import math
from dataclasses import replace

import numpy as np
import optuna
import pytest
from optuna.trial import TrialState
from oracles import best_feasible, is_feasible, named

import tuning.refine as refine_mod
from model.dae import IntegratorOptions
from tuning import search
from tuning.cli import run_cli
from tuning.gains_io import load_gains
from tuning.objective import Objective
from tuning.problem import Problem
from tuning.refine import SmoothProblem, refine
from tuning.search import SearchConfig, run_search
from tuning.space import gains_to_params, params_to_gains


@pytest.fixture(autouse=True)
def _scratch_cwd(tmp_path_factory, monkeypatch):
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))  # CasADi may write jit_tmp.c into the cwd


def _feasible(t: optuna.trial.FrozenTrial) -> bool:
    """The stated rule, not tuning.study's: complete, and every named constraint <= 0."""
    return t.state == TrialState.COMPLETE and is_feasible(t)


# A smooth model takes seconds to build: one bsmc model for the tests below that need one but not a particular
# duration or tolerance (3 s: 2 s of the rms window, whose row is curved, and the peak and conv rows)
@pytest.fixture(scope="module")
def bsmc_obj() -> Objective:
    obj = Objective("bsmc", (2,), duration=3.0)
    obj.baseline()  # cached on the objective: the same bounds for every test
    return obj


def _state(problem: SmoothProblem) -> dict:
    """What a test could leave changed on a shared model: its attributes (rebound, added, removed), the arrays'
    and rows' contents, the objective's fields. solve() makes its own _Model (deadline, cache) per call."""
    def seen(v):
        if isinstance(v, np.ndarray):
            return v.tobytes()
        return repr(v) if isinstance(v, list | Objective | IntegratorOptions) else id(v)

    return {k: seen(v) for k, v in vars(problem).items()}


@pytest.fixture(scope="module")
def _bsmc_model(bsmc_obj) -> tuple[SmoothProblem, dict]:
    problem = SmoothProblem(bsmc_obj)  # the model refine() builds: OPTIONS
    return problem, _state(problem)


@pytest.fixture
def bsmc_model(_bsmc_model) -> SmoothProblem:
    problem, built = _bsmc_model
    assert _state(problem) == built, "an earlier test changed the shared smooth model"
    return problem


@pytest.fixture(scope="module")
def _search_models() -> dict:
    return {}


@pytest.fixture
def search_model(_search_models, monkeypatch) -> list:
    """refine() builds its model from the search's objective; the searches below differ only in their seed, which
    only a random disturbance reads (DisturbanceSpec.vector), so they share one model, built by the first.
    Returns the objectives refine() asked a model for."""
    asked, build = [], refine_mod.SmoothProblem

    def shared(obj: Objective) -> SmoothProblem:
        asked.append(obj)
        assert obj.disturbance != "random" and not obj.robust, "the seed would matter"
        key = repr(replace(obj, seed=0, robust_seed=0))
        if key not in _search_models:
            problem = build(obj)
            _search_models[key] = problem, _state(problem)
        problem, built = _search_models[key]
        assert _state(problem) == built, "an earlier search changed the shared smooth model"
        return problem

    monkeypatch.setattr(refine_mod, "SmoothProblem", shared)
    return asked


def _start(obj: Objective) -> dict:
    """A point off the defaults, where the requirement rows are not all flat (the rms one is curved)."""
    p = gains_to_params(obj.controller, obj.default_gains)
    return {k: v * (1.3 if k.startswith("c1") else 0.8 if k.startswith("mu") else 1.0) for k, v in p.items()}


def _ad_against_fd(tight: SmoothProblem, fine: SmoothProblem, x: np.ndarray, row: str):
    """d/dx of the cost and of one requirement row: by AD (what IPOPT calls: the cached forward-mode Jacobian,
    with the chain rule through y, since the rows are closed-form in y) from `tight`, and by central
    differences from `fine`. Asserts agreement to 1e-3 relative, or 1e-3 x the largest entry of its row."""
    model = refine_mod._Model(tight.y, tight.yj)
    J, y = model.jacobian(x), model.values(x)
    k = [r.name for r in tight.rows].index(row)

    def outputs(y):
        return np.array([float(tight.cost(y)), float(tight.constraints(y)[k])])

    h = 1e-6
    ad = np.array([(outputs(y + h * e) - outputs(y - h * e)) / (2 * h) for e in np.eye(y.size)]).T @ J  # (2, n)
    step = 1e-3
    fd = np.column_stack([(outputs(np.asarray(fine.y(x + step * e)).ravel())
                           - outputs(np.asarray(fine.y(x - step * e)).ravel())) / (2 * step)
                          for e in np.eye(tight.n)])
    scale = np.max(np.abs(ad), axis=1, keepdims=True)
    ok = (np.abs(ad - fd) <= 1e-3 * np.abs(ad)) | (np.abs(ad - fd) <= 1e-3 * scale)
    assert ok.all(), f"{tight.obj.controller}: AD {ad[~ok]} against FD {fd[~ok]}"
    assert np.all(scale > 0)
    return y


def test_ad_of_the_cost_and_of_the_rms_row_agrees_with_central_differences(bsmc_obj, bsmc_model):
    """The AD of the model IPOPT is given (OPTIONS, 1e-8) against central differences of a 1e-11 one."""
    obj, tight = bsmc_obj, bsmc_model
    fine = SmoothProblem(obj, IntegratorOptions(reltol=1e-11, abstol=1e-13, max_num_steps=1_000_000))
    x = tight.x_of(_start(obj))
    y = _ad_against_fd(tight, fine, x, "s2_rms_2")
    # the smooth cost is the trial's own cost (same quadrature, another tolerance)
    ev = obj.evaluate(params_to_gains("bsmc", tight.params_of(x)))
    assert math.isclose(float(tight.cost(y)), ev.value, rel_tol=1e-4)


@pytest.mark.parametrize("controller", ["pd", "bsp", "bsmc-lyap", "ctc", "stsmc"])
def test_ad_agrees_with_central_differences_for_every_other_controller(controller):
    """The same check as for bsmc, per controller, shorter (1.5 s runs, so 0.5 s of the rms window) and with one
    model at reltol 1e-10 for both columns: the cost and the rms row of joint 2."""
    obj = Objective(controller, (2,), duration=1.5)
    problem = SmoothProblem(obj, IntegratorOptions(reltol=1e-10, abstol=1e-12, max_num_steps=1_000_000))
    p = gains_to_params(controller, obj.default_gains)
    groups = list(dict.fromkeys(k.rsplit("_", 1)[0] for k in p))  # off the defaults: 1.3 x the first gain, 0.8 x
    x = problem.x_of({k: v * {groups[0]: 1.3, groups[1]: 0.8}.get(k.rsplit("_", 1)[0], 1.0) for k, v in p.items()})
    _ad_against_fd(problem, problem, x, "s2_rms_2")


class _Clock:
    """A perf_counter that stands still: the budget arithmetic without the machine's speed in it."""

    def __init__(self, now: float = 1000.0) -> None:
        self.now = now

    def perf_counter(self) -> float:
        return self.now


def test_ipopt_gets_what_is_left_of_the_budget_less_one_gradient(monkeypatch, bsmc_obj, bsmc_model):
    obj, problem = bsmc_obj, bsmc_model
    seen = {}
    real = refine_mod.ca.nlpsol

    def nlpsol(name, plugin, nlp, opts):
        seen.update(opts["ipopt"])
        return real(name, plugin, nlp, opts)

    monkeypatch.setattr(refine_mod.ca, "nlpsol", nlpsol)
    monkeypatch.setattr(refine_mod, "MAX_ITER", 1)
    clock = _Clock()
    monkeypatch.setattr(refine_mod, "time", clock)
    monkeypatch.setattr(refine_mod._Model, "gradient_seconds", lambda self: 2.5)
    x = problem.x_of(_start(obj))
    refine_mod.solve(problem, x, until=clock.now + 30.0)
    assert seen["max_wall_time"] == 30.0 - 2.5  # what is left, less one gradient
    refine_mod.solve(problem, x)
    assert seen["max_wall_time"] == refine_mod.MAX_WALL  # no budget: IPOPT's own cap per start
    with pytest.raises(refine_mod.OutOfTime, match="a gradient takes about 2.5 s"):
        refine_mod.solve(problem, x, until=clock.now + 2.0)  # less than one gradient left
    # the model refuses a run that would end past its deadline, without running it (NaN: IPOPT cuts the step)
    late = refine_mod._Model(problem.y, problem.yj, until=clock.now + 1.0)
    assert np.isnan(late.jacobian(x)).all() and late.timed_out and late.calls == {"y": 0, "jac": 0}
    late.t_y = 2.0
    assert np.isnan(late.values(x)).all() and late.calls == {"y": 0, "jac": 0}
    assert np.isfinite(refine_mod._Model(problem.y, problem.yj, until=clock.now + 1.0).values(x)).all()


def test_n_starts_share_what_is_left_of_the_budget(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(refine_mod, "time", clock)
    untils = []

    def refine_from(problem, start, run_trial, log, stop, note, stands, until, limit):
        untils.append(until)
        return refine_mod.Outcome(start.number, 1.0, True)

    monkeypatch.setattr(refine_mod, "refine_from", refine_from)
    starts = [optuna.trial.create_trial(value=1.0), optuna.trial.create_trial(value=2.0)]
    out = refine(None, None, 2, None, lambda s: None, starts=starts, problem=object(), budget=20.0)
    assert len(out) == 2 and untils == [clock.now + 10.0, clock.now + 20.0]


def test_a_budget_below_the_minimum_builds_nothing_and_names_the_flag(monkeypatch):
    def no_build(obj):
        raise AssertionError("nothing may be built below MIN_BUDGET")

    monkeypatch.setattr(refine_mod, "SmoothProblem", no_build)
    starts = [optuna.trial.create_trial(value=1.0)]
    for limit in ("--refine-time", "--timeout"):
        lines = []
        out = refine(None, None, 1, None, lines.append, starts=starts, budget=refine_mod.MIN_BUDGET - 0.1,
                     limit=limit)
        assert out == [] and len(lines) == 1
        assert "below the 10 s" in lines[0] and limit in lines[0] and "the search's best stands" in lines[0]


def test_a_budget_too_short_for_one_iteration_records_nothing_and_says_so(bsmc_obj, bsmc_model):
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    obj, problem = bsmc_obj, bsmc_model
    study = optuna.create_study()
    study.enqueue_trial(_start(obj))
    study.optimize(lambda tr: obj(tr), n_trials=1)
    lines = []

    def never(params, attrs):
        raise AssertionError("no trial may be recorded without an IPOPT step")

    [out] = refine(obj, study, 1, never, lines.append, starts=[study.trials[0]], problem=problem, budget=1e-3,
                   limit="--refine-time")  # what the command passes: its flag (the library's default: refine_time)
    assert not out.improved and out.tried == []
    assert "no time for an IPOPT iteration" in lines[-1] and "--refine-time" in lines[-1]
    assert "the search's best stands" in lines[-1]


def test_the_default_budget_is_the_search_time_and_never_past_the_timeout():
    study = optuna.create_study()
    t0 = datetime.datetime(2026, 1, 1)
    for k, (secs, attrs) in enumerate([(2.0, {}), (3.0, {}), (50.0, {"source": "refine"})]):
        study.add_trial(optuna.trial.FrozenTrial(
            number=k, state=TrialState.COMPLETE, value=1.0 + k, datetime_start=t0,
            datetime_complete=t0 + datetime.timedelta(seconds=secs), params={}, distributions={}, user_attrs=attrs,
            system_attrs={}, intermediate_values={}, trial_id=k))
    assert [refine_mod.trial_seconds(t) for t in study.trials] == [2.0, 3.0, 50.0]
    cfg = SearchConfig(Problem(scenarios=(2,)), refine=1)
    assert search.refine_budget(cfg, study, 17.0) == (17.0, "refine_time")  # as long as this run's trials took
    assert search.refine_budget(replace(cfg, refine_time=5.0), study, 17.0) == (5.0, "refine_time")
    assert search.refine_budget(replace(cfg, timeout=30.0), study, 17.0) == (13.0, "timeout")  # what it leaves
    assert search.refine_budget(replace(cfg, timeout=30.0, refine_time=6.0), study, 17.0) == (6.0, "refine_time")
    assert search.refine_budget(cfg, study, None) == (5.0, "refine_time")  # --trials 0: the search's trials only
    # the search's share of --timeout: all of it without --refine, else what --refine-time leaves (half by default)
    assert search.search_time_limit(replace(cfg, refine=0, timeout=600.0)) == 600.0
    assert search.search_time_limit(replace(cfg, timeout=600.0)) == 300.0
    assert search.search_time_limit(replace(cfg, timeout=600.0, refine_time=10.0)) == 590.0
    assert search.search_time_limit(cfg) is None


def test_refine_with_two_workers_refines_in_the_parent_after_the_workers(tmp_path, monkeypatch, search_model):
    monkeypatch.setattr(refine_mod, "MAX_ITER", 4)
    lines = []
    res = run_search(SearchConfig(Problem(scenarios=(2,)), trials=8, workers=2, seed=5, refine=1, refine_time=600.0,
                                  storage=f"journal:{tmp_path / 'j.log'}", export=str(tmp_path / "g.yaml"),
                                  progress=False), log=lines.append)
    trials = res.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    searched = [t for t in trials if t.user_attrs.get("source") != "refine"]
    refined = [t for t in trials if t.user_attrs.get("source") == "refine"]
    assert len(searched) == 8  # the workers' trials, then the refinement's own
    best = best_feasible(searched)
    assert refined and all(t.user_attrs["refined_from"] == best.number for t in refined)
    assert min(t.number for t in refined) > max(t.number for t in searched)
    # after the workers: every refined trial began once the last searched one had ended
    assert min(t.datetime_start for t in refined) >= max(t.datetime_complete for t in searched)
    assert search_model == [res.objective]  # the model of the search's own objective, built in the parent
    # the budget reached the refinement, and the recorded refine time covers the refinement's own trials
    assert res.refine_budget == 600.0
    [head] = [ln for ln in lines if ln.startswith(f"refine from trial {best.number} ")]
    assert "of the budget of 600.0 s)" in head
    assert res.refine_wall >= sum((t.datetime_complete - t.datetime_start).total_seconds() for t in refined)
    gf = load_gains(res.export_path)
    assert gf.tuned["value"] <= best.values[0] and _feasible(res.study.trials[gf.tuned["trial"]])


def _in_memory_run_trial(study, obj):
    def run_trial(params, attrs):
        study.enqueue_trial(params, user_attrs=attrs)
        study.optimize(lambda tr: obj(tr), n_trials=1)
        return study.trials[-1]
    return run_trial


def test_a_refinement_from_an_infeasible_start_comes_back_feasible_or_says_it_failed(monkeypatch, bsmc_obj,
                                                                                       bsmc_model):
    monkeypatch.setattr(refine_mod, "MAX_ITER", 8)
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    obj = bsmc_obj
    study = optuna.create_study()
    bad = gains_to_params("bsmc", obj.default_gains)
    bad["eta_1"] *= 1.1  # a larger command at t = 0 than the baseline's: the peak requirement fails
    study.enqueue_trial(bad)
    study.optimize(lambda tr: obj(tr), n_trials=1)
    start = study.trials[0]
    assert start.state == TrialState.COMPLETE and named(start)["s2_peak_1"] > 0, named(start)
    lines = []
    [out] = refine(obj, study, 1, _in_memory_run_trial(study, obj), lines.append, starts=[start], problem=bsmc_model)
    assert len(lines) == 2 and lines[0].startswith(f"refine from trial {start.number}")
    tried = [t for t in study.trials if t.user_attrs.get("source") == "refine"]
    assert [t.number for t in tried] == out.tried and 1 <= len(tried) <= refine_mod.MAX_TRIALS
    assert all(t.user_attrs["refined_from"] == start.number for t in tried)
    # it must come back feasible here (8 iterations from a 10 % peak violation); "feasible now" says so
    assert out.improved, lines[1]
    t = study.trials[out.trial]
    assert _feasible(t), "a refined trial reported better must be feasible"
    assert lines[1].startswith(f"refine: trial {start.number} -> trial {t.number}") and "feasible now" in lines[1]
    assert best_feasible(study.trials).number == t.number
    # every candidate tried before the kept one failed the trial's own check
    assert all(not _feasible(u) for u in tried if u.number != t.number)


def test_a_refinement_that_cannot_help_leaves_nothing_feasible_and_says_so(monkeypatch, bsmc_obj, bsmc_model):
    """The failure branch on purpose: every candidate the trial evaluates comes back infeasible."""
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    obj = bsmc_obj
    study = optuna.create_study()
    bad = gains_to_params("bsmc", obj.default_gains)
    bad["eta_1"] *= 1.1
    study.enqueue_trial(bad)
    study.optimize(lambda tr: obj(tr), n_trials=1)
    start = study.trials[0]
    monkeypatch.setattr(refine_mod, "MAX_ITER", 2)

    def run_infeasible(params, attrs):  # the trial's check says no to everything (a stand-in objective)
        study.enqueue_trial(params, user_attrs=attrs)
        study.optimize(lambda tr: (tr.set_constraint("s2_peak_1", 1.0), 1.0)[1], n_trials=1)
        return study.trials[-1]

    lines = []
    [out] = refine(obj, study, 1, run_infeasible, lines.append, starts=[start], problem=bsmc_model)
    assert not out.improved and out.trial is None
    assert "the search's best stands" in lines[-1]
    assert 1 <= len(out.tried) <= refine_mod.MAX_TRIALS
    assert best_feasible(study.trials) is None  # nothing feasible to export as tuned


def test_the_refined_export_is_never_worse_and_is_feasible(tmp_path, monkeypatch, search_model):
    monkeypatch.setattr(refine_mod, "MAX_ITER", 8)
    lines = []
    res = run_search(SearchConfig(Problem(scenarios=(2,)), trials=12, seed=3, refine=1, refine_time=600.0,
                                  storage=f"journal:{tmp_path / 'j.log'}", export=str(tmp_path / "g.yaml"),
                                  progress=False), log=lines.append)
    trials = res.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    searched = [t for t in trials if t.user_attrs.get("source") != "refine"]
    refined = [t for t in trials if t.user_attrs.get("source") == "refine"]
    search_best = best_feasible(searched)
    assert refined and all(t.user_attrs["refined_from"] == search_best.number for t in refined)
    assert any(ln.startswith(f"refine from trial {search_best.number}") for ln in lines)
    assert res.export_path == tmp_path / "g.yaml"  # the tuned name: feasible in the trial and in the replay
    gf = load_gains(res.export_path)
    exported = res.study.trials[gf.tuned["trial"]]
    assert _feasible(exported) and gf.tuned["meets_requirements"]
    assert gf.tuned["value"] <= search_best.values[0]
    # 12 trials leave the search far from any optimum: 8 IPOPT iterations beat it, and that trial is the export
    assert exported.user_attrs.get("source") == "refine" and gf.tuned["value"] < search_best.values[0]
    # the export comes after the refinement: it is the best of everything feasible, refined trials included
    assert gf.tuned["value"] == best_feasible(trials).values[0]
    assert gf.gains == params_to_gains("bsmc", exported.params)


@pytest.mark.parametrize("extra", [["--refine", "-1"], ["--refine", "--scenario", "3"],
                                   ["--refine", "2", "--robust", "2"], ["--refine", "--multi-objective",
                                                                        "--scenario", "1", "2"],
                                   ["--refine", "--sample-rate", "1000"], ["--refine", "--refine-time", "0"],
                                   ["--refine-time", "5"], ["--refine", "--timeout", "10", "--refine-time", "10"]])
def test_bad_refine_input_is_exit_2_in_one_line_and_creates_nothing(tmp_path, capsys, extra):
    argv = ["--scenario", "2", "--trials", "2", "--storage", f"journal:{tmp_path / 'j.log'}",
            "--export", str(tmp_path / "out" / "g.yaml"), *extra]
    rc = run_cli(search.main, argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "--refine" in err
    assert list(tmp_path.iterdir()) == []
