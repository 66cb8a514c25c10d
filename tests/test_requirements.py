"""Design requirements as trial constraints (tuning/requirements.py, tuning/search.py).

Expectations come from the stated definitions (the module docstring of tuning/requirements.py
and the search's help), not from the tool's own output: bounds are written out from the rules
(conv + 1 ms, rms 1.001 x + 1e-6 rad, peak 1.002 x or tau_max or --max-torque), and the
searches' outcomes are checked against what the stored trials imply.
"""

import math
import subprocess
import sys

import optuna
import pytest
import yaml
from optuna.trial import TrialState
from oracles import is_feasible, named

from tuning.objective import scenario_metrics
from tuning.problem import Problem
from tuning.requirements import (
    TUNER_MARGIN,
    BaselineMetrics,
    Requirement,
    RequirementError,
    bounds,
    load_requirements,
    parse_requirement,
    verdict,
)
from tuning.search import SearchConfig, main
from tuning.storage import open_storage, study_names

NAN = math.nan


# ---------------------------------------------------------------- helpers
def journal(tmp_path, name="j.log"):
    return f"journal:{tmp_path / name}"


def load(url, name):
    return optuna.load_study(study_name=name, storage=open_storage(url))


def complete(study):
    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


def read_tuned(path):
    return yaml.safe_load(path.read_text())["tuned"]


def run_cli(args, env, cwd):
    return subprocess.run([sys.executable, "-m", "tuning.search", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)


def rms_tuner_bound(x):
    """The tightened bound the tuner checks an rms requirement x against (docstring: TUNER_MARGIN)."""
    return max(x * (1.0 - TUNER_MARGIN["rms"]) - TUNER_MARGIN["rms_abs"], 0.5 * x)


# ---------------------------------------------------------------- 1. parser
def test_tuner_rms_bound_literal_values():
    """The tuner's RMS bound in numbers (not the formula again): 0.1 % and 0.5 urad tighter, never below half."""
    import numpy as np

    from tuning.requirements import tuner_bound

    np.testing.assert_allclose(tuner_bound("rms", np.array([1e-4, 1.5e-6, 1e-6])), [9.94e-5, 9.985e-7, 5e-7],
                               rtol=1e-12)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("rms<=0.2mrad", Requirement("rms", 2e-4)),
        ("rms<=0.35mrad", Requirement("rms", 3.5e-4)),
        ("rms<=5urad", Requirement("rms", 5e-6)),
        ("rms<=3urad", Requirement("rms", 3e-6)),
        ("rms<=1e-4rad", Requirement("rms", 1e-4)),
        ("rms<=+2e-4", Requirement("rms", 2e-4)),
        ("conv<=0.3", Requirement("conv", 0.3)),
        ("conv<=150ms", Requirement("conv", 0.15)),
        ("conv<=250ms", Requirement("conv", 0.25)),
        ("s2:conv_1<=0.15s", Requirement("conv", 0.15, joint=1, scenario=2)),
        ("  s2:conv_1 <= 0.15 s ", Requirement("conv", 0.15, joint=1, scenario=2)),
        ("s4:rms_3<=0.2mrad", Requirement("rms", 2e-4, joint=3, scenario=4)),
        ("peak<=30", Requirement("peak", 30.0)),
        ("peak_2<=30 N m", Requirement("peak", 30.0, joint=2)),
        ("chatter<=500", Requirement("chatter", 500.0)),
        ("rms=off", Requirement("rms", None)),
        ("rms = off", Requirement("rms", None)),
        ("s3:peak_1=off", Requirement("peak", None, joint=1, scenario=3)),
        ("rms<=1.2345678901234e-4", Requirement("rms", 1.2345678901234e-4)),
    ],
)
def test_valid_requirement_parses_to_si_and_round_trips(text, expected):
    r = parse_requirement(text)
    assert r == expected  # the bound is the float nearest the stated decimal value in SI, exactly
    again = parse_requirement(str(r))
    assert again == r, f"{text!r} -> str {str(r)!r} -> {again!r}"
    assert str(again) == str(r)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("rms<0.1", "cannot read"),
        ("rms<=-1", "positive"),
        ("rms<=0", "positive"),
        ("rms<=0.5urad", "cannot be checked"),
        ("rms<=nan", "cannot read"),
        ("rms<=inf", "positive"),
        ("rms<=1parsec", "unit"),
        ("conv<=1mrad", "unit"),
        ("rms<=1e", "not a number"),
        ("foo<=1", "unknown metric"),
        ("conv_4<=0.1", "joint 4"),
        ("conv_0<=0.1", "joint 0"),
        ("", "cannot read"),
        ("rms<=", "cannot read"),
    ],
)
def test_invalid_requirement_names_the_flag(text, needle):
    with pytest.raises(RequirementError) as exc:
        parse_requirement(text, "--require")  # the source the command line gives (the library's: requirements)
    msg = str(exc.value)
    assert msg.startswith("--require"), msg
    assert needle in msg, msg
    assert isinstance(exc.value, ValueError)  # the CLI maps ValueError to exit 2


def test_requirements_file(tmp_path):
    good = tmp_path / "req.yaml"
    good.write_text("require: [rms<=0.2mrad, 's2:conv_1<=150ms', peak=off]\n")
    assert load_requirements(good) == [Requirement("rms", 2e-4), Requirement("conv", 0.15, 1, 2),
                                       Requirement("peak", None)]

    missing = tmp_path / "missing.yaml"
    missing.write_text("requires: [rms<=0.2mrad]\n")
    extra = tmp_path / "extra.yaml"
    extra.write_text("require: [rms<=0.2mrad]\nother: 1\n")
    not_list = tmp_path / "notlist.yaml"
    not_list.write_text("require: rms<=0.2mrad\n")
    not_map = tmp_path / "notmap.yaml"
    not_map.write_text("- rms<=0.2mrad\n")
    for p in (missing, extra, not_list, not_map):
        with pytest.raises(RequirementError, match="--requirements") as exc:
            load_requirements(p, "--requirements")
        assert str(p) in str(exc.value)

    bad_entry = tmp_path / "bad.yaml"
    bad_entry.write_text("require: [rms<=0.2mrad, rms<=1parsec]\n")
    with pytest.raises(RequirementError, match="--requirements") as exc:
        load_requirements(bad_entry, "--requirements")
    assert str(bad_entry) in str(exc.value) and "unit" in str(exc.value)

    with pytest.raises(RequirementError):
        load_requirements(tmp_path / "does-not-exist.yaml")


# ---------------------------------------------------------------- 2. bounds
BASE = BaselineMetrics(conv=(0.1, NAN, 0.3), rms=(1e-4, 2e-4, 3e-4), peak=(10.0, 20.0, 30.0),
                       chatter=(1.0, 2.0, 3.0))


def same(a, b):
    """Equal arrays to 1e-12 relative, NaN where NaN."""
    return list(a) == pytest.approx(list(b), rel=1e-12, abs=0.0, nan_ok=True)


def test_default_bounds_are_no_worse_than_baseline():
    b = bounds(BASE, 2, [], tau_max=None, max_torque=None)
    assert same(b["conv"], [0.101, NAN, 0.301])  # + 1 ms; none where the baseline never converged
    assert same(b["rms"], [1.001 * 1e-4 + 1e-6, 1.001 * 2e-4 + 1e-6, 1.001 * 3e-4 + 1e-6])
    assert same(b["peak"], [10.02, 20.04, 30.06])
    assert all(math.isnan(v) for v in b["chatter"])  # no default chatter requirement


def test_tau_max_and_max_torque_replace_the_peak_bound():
    assert same(bounds(BASE, 3, [], tau_max=50.0, max_torque=None)["peak"], [50.0] * 3)
    assert same(bounds(BASE, 3, [], tau_max=50.0, max_torque=40.0)["peak"], [40.0] * 3)
    assert same(bounds(BASE, 2, [], tau_max=None, max_torque=40.0)["peak"], [40.0] * 3)
    # the other metrics keep their defaults
    assert same(bounds(BASE, 3, [], tau_max=50.0, max_torque=40.0)["conv"], [0.101, NAN, 0.301])


def test_a_statement_replaces_only_the_cells_it_names():
    default = bounds(BASE, 2, [], None, None)
    b = bounds(BASE, 2, [parse_requirement("s2:rms_1<=5e-5")], None, None)
    assert same(b["rms"], [5e-5, default["rms"][1], default["rms"][2]])
    for m in ("conv", "peak", "chatter"):
        assert same(b[m], default[m])
    # a statement for another scenario changes nothing here
    b3 = bounds(BASE, 2, [parse_requirement("s3:rms_1<=5e-5")], None, None)
    assert same(b3["rms"], default["rms"])
    # a joint that never converged in the baseline gets a bound when one is stated
    bc = bounds(BASE, 2, [parse_requirement("conv_2<=0.2")], None, None)
    assert same(bc["conv"], [0.101, 0.2, 0.301])
    # all joints; a later statement wins
    assert same(bounds(BASE, 2, [parse_requirement("rms<=1e-3"), parse_requirement("rms_2<=2e-3")],
                       None, None)["rms"], [1e-3, 2e-3, 1e-3])
    assert same(bounds(BASE, 2, [parse_requirement("rms_2<=2e-3"), parse_requirement("rms<=1e-3")],
                       None, None)["rms"], [1e-3, 1e-3, 1e-3])
    assert same(bounds(BASE, 2, [parse_requirement("chatter_3<=500")], None, None)["chatter"], [NAN, NAN, 500.0])
    # a stated peak replaces the drive's tau_max in its cell
    assert same(bounds(BASE, 3, [parse_requirement("peak_1<=30")], 50.0, None)["peak"], [30.0, 50.0, 50.0])


def test_off_drops_the_default():
    b = bounds(BASE, 2, [parse_requirement("rms=off")], None, None)
    assert all(math.isnan(v) for v in b["rms"])
    assert same(b["conv"], [0.101, NAN, 0.301])
    b = bounds(BASE, 2, [parse_requirement("conv_1=off")], None, None)
    assert same(b["conv"], [NAN, NAN, 0.301])
    b = bounds(BASE, 3, [parse_requirement("s3:peak=off")], 50.0, None)
    assert all(math.isnan(v) for v in b["peak"])


# ---------------------------------------------------------------- 3. verdict
@pytest.mark.parametrize(
    "metric, value, base, bound, expected",
    [
        ("rms", 1e-4, 2e-4, 3e-4, "better"),
        ("rms", 2.5e-4, 2e-4, 3e-4, "worse"),
        ("rms", 3e-4, 2e-4, 3e-4, "worse"),  # at the bound: met (<=)
        ("rms", 4e-4, 2e-4, 3e-4, "violated"),
        ("rms", 2e-4, 2e-4, 3e-4, "same"),
        ("rms", 4e-4, 2e-4, NAN, "worse"),  # no requirement: compared with the baseline only
        ("rms", 1e-4, 2e-4, NAN, "better"),
        ("peak", 60.0, 30.0, 50.0, "violated"),
        ("peak", 40.0, 30.0, 50.0, "worse"),
        ("conv", 0.05, 0.1, 0.101, "better"),
        ("conv", 0.1005, 0.1, 0.101, "worse"),
        ("conv", 0.2, 0.1, 0.101, "violated"),
        ("conv", NAN, 0.1, 0.101, "violated"),  # never converges against a finite bound
        ("conv", NAN, NAN, 0.5, "violated"),
        ("conv", 0.4, NAN, NAN, "better"),  # converges where the baseline never does
        ("conv", 0.4, NAN, 0.5, "better"),
        ("conv", 0.6, NAN, 0.5, "violated"),
        ("conv", NAN, NAN, NAN, "same"),  # neither converges
        ("conv", NAN, 0.1, NAN, "worse"),  # never converging is worse than converging at 0.1 s
    ],
)
def test_verdict(metric, value, base, bound, expected):
    assert verdict(metric, value, base, bound) == expected


# ---------------------------------------------------------------- 4. a stated requirement changes the best
def test_stated_requirement_changes_which_trial_is_best(tmp_path, capsys):
    """A requirement stated on the command line changes which trial is best: a tight RMS bound
    excludes a trial that is otherwise best. Both studies score the same fixed set of gains
    (the second gets the first's trials enqueued, in order), so only the constraint differs."""
    url1, url2 = journal(tmp_path, "j1.log"), journal(tmp_path, "j2.log")
    out1, out2 = tmp_path / "one.yaml", tmp_path / "two.yaml"
    common = ["--scenario", "2", "--seed", "1", "--no-summary"]
    assert main([*common, "--trials", "60", "--storage", url1, "--study", "one", "--export", str(out1)]) == 0
    s1 = load(url1, "one")
    done1 = complete(s1)
    feas1 = [t for t in done1 if is_feasible(t)]
    assert done1[0].number == 0 and done1[0].user_attrs.get("baseline") is True
    assert is_feasible(done1[0]), "the baseline must meet 'no worse than the baseline'"
    best1 = min(feas1, key=lambda t: (t.value, t.number))
    # best = the best feasible trial, which here is not the unconstrained best
    assert s1.best_trial.number == best1.number
    assert read_tuned(out1)["trial"] == best1.number and read_tuned(out1)["meets_requirements"] is True
    assert min(t.value for t in done1) < best1.value, "precondition: some infeasible trial scores better"

    # X just below the best's joint-1 RMS: the best then violates it
    rms_best = scenario_metrics(best1, 2)["rms"][0]
    x = rms_best * (1 - 1e-6)
    tight = rms_tuner_bound(x)
    expect_feasible2 = {t.number for t in feas1 if scenario_metrics(t, 2)["rms"][0] <= tight}
    assert best1.number not in expect_feasible2
    assert expect_feasible2, "precondition: another feasible trial of run 1 has a lower joint-1 RMS"
    expected_best2 = min((t for t in feas1 if t.number in expect_feasible2), key=lambda t: (t.value, t.number))
    req = f"s2:rms_1<={x!r}"
    assert parse_requirement(req).bound == x

    # study 2: created by the tool (trial 0 = the baseline), then the rest of run 1's trials, in order
    args2 = [*common, "--require", req, "--storage", url2, "--study", "two", "--export", str(out2)]
    rc = main([*args2, "--total", "1"])
    assert rc == (0 if 0 in expect_feasible2 else 1)
    s2 = load(url2, "two")
    assert s2.user_attrs["config"]["requirements"]["stated"] == [str(parse_requirement(req))]
    rest = [t for t in done1 if t.number > 0]
    for t in rest:
        s2.enqueue_trial(dict(t.params))
    assert main([*args2, "--trials", str(len(rest))]) == 0
    capsys.readouterr()

    s2 = load(url2, "two")
    done2 = complete(s2)
    assert len(done2) == len(done1)
    for a, b in zip(done1, done2, strict=True):  # the same gains, the same scores
        assert b.params == a.params
        assert b.value == pytest.approx(a.value, rel=1e-9)
        assert scenario_metrics(b, 2)["rms"] == pytest.approx(scenario_metrics(a, 2)["rms"], rel=1e-9)
    by_params = {tuple(sorted(t.params.items())): t for t in done2}
    excluded = by_params[tuple(sorted(best1.params.items()))]
    assert not is_feasible(excluded) and named(excluded)["s2_rms_1"] > 0
    # the violation is relative to the stated bound, not the tightened one
    assert named(excluded)["s2_rms_1"] == pytest.approx((rms_best - tight) / x, rel=1e-6)
    assert {t.number for t in done2 if is_feasible(t)} == expect_feasible2

    best2 = s2.best_trial
    assert best2.params != best1.params
    assert best2.params == expected_best2.params
    assert scenario_metrics(best2, 2)["rms"][0] <= x < scenario_metrics(best1, 2)["rms"][0]
    tuned2 = read_tuned(out2)
    assert tuned2["trial"] == best2.number and tuned2["meets_requirements"] is True
    assert tuned2["requirements_stated"] == [str(parse_requirement(req))]


# ---------------------------------------------------------------- 5. nothing feasible
@pytest.mark.parametrize("summary", [False, True], ids=["no-summary", "summary"])
def test_no_feasible_trial_exits_1_and_exports_only_the_least_violating(tmp_path, capsys, summary):
    url = journal(tmp_path)
    out = tmp_path / "g.yaml"
    args = ["--scenario", "2", "--trials", "4", "--seed", "0", "--require", "rms<=1urad", "--storage", url,
            "--study", "imp", "--export", str(out)] + ([] if summary else ["--no-summary"])
    assert main(args) == 1
    text = capsys.readouterr().out
    done = complete(load(url, "imp"))
    assert len(done) == 4 and not any(is_feasible(t) for t in done)
    closest = min(done, key=lambda t: (sum(max(v, 0.0) for v in named(t).values()), t.value))
    assert "no trial meets the requirements" in text
    assert f"least violating is trial {closest.number}" in text
    infeasible = tmp_path / "g.infeasible.yaml"
    assert infeasible.exists() and not out.exists()
    tuned = read_tuned(infeasible)
    assert tuned["meets_requirements"] is False
    assert tuned["trial"] == closest.number
    assert tuned["requirements_stated"] == ["rms<=1e-06"]
    if summary:
        assert any(r["metric"] == "rms" and r["verdict"] == "violated" for r in tuned["requirements"])


# ---------------------------------------------------------------- 6. --trials 0
def test_trials_0_exports_the_best_without_adding_trials(tmp_path, capsys):
    url = journal(tmp_path)
    out = tmp_path / "g.yaml"
    args = ["--scenario", "2", "--seed", "2", "--storage", url, "--study", "s", "--export", str(out), "--no-summary"]
    assert main([*args, "--trials", "5"]) == 0
    study = load(url, "s")
    n, best = len(study.trials), study.best_trial
    out.unlink()
    assert main([*args, "--trials", "0"]) == 0
    capsys.readouterr()
    assert len(load(url, "s").trials) == n
    assert read_tuned(out)["trial"] == best.number

    with pytest.raises(ValueError, match="no study 'other'"):  # the CLI's exit 2
        main([*args[:-5], "--study", "other", "--export", str(tmp_path / "o.yaml"), "--no-summary", "--trials", "0"])
    assert study_names(open_storage(url)) == ["s"]
    assert not (tmp_path / "o.yaml").exists()


def test_trials_0_without_the_study_exits_2_and_creates_nothing(tmp_path, cli_env):
    log = tmp_path / "none.log"
    r = run_cli(["--scenario", "2", "--trials", "0", "--storage", f"journal:{log}", "--study", "s",
                 "--export", str(tmp_path / "g.yaml")], cli_env, tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "no study" in r.stderr and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- 7. --total
def test_total_runs_until_the_study_holds_n_trials(tmp_path, capsys):
    url = journal(tmp_path)
    args = ["--scenario", "2", "--seed", "4", "--storage", url, "--study", "t", "--export", str(tmp_path / "g.yaml"),
            "--no-summary"]
    assert main([*args, "--trials", "4"]) == 0
    assert len(load(url, "t").trials) == 4
    assert main([*args, "--total", "7"]) == 0
    assert len(load(url, "t").trials) == 7
    assert main([*args, "--total", "3"]) == 0
    assert len(load(url, "t").trials) == 7
    capsys.readouterr()


# ---------------------------------------------------------------- 8. the study's config
@pytest.mark.parametrize("scale", [0.5, 1.0, 2.0])
def test_baseline_meets_its_own_default_requirements(scale):
    """'No worse than the baseline': the default gains meet the defaults, whatever the disturbance scale."""
    obj = SearchConfig(Problem(scenarios=(2,), disturbance_scale=scale)).objective()
    ev = obj.evaluate(obj.default_gains)
    assert ev.constraints
    assert ev.feasible, {k: v for k, v in ev.constraints.items() if v > 0}


def test_disturbance_scale_is_recorded_and_a_mismatch_refused(tmp_path, cli_env, capsys):
    url = journal(tmp_path)
    out = tmp_path / "ds.yaml"
    # conv=off: this test is about the recorded config; the baseline's own feasibility at scale 2 is
    # the test above
    base = ["--scenario", "2", "--trials", "2", "--seed", "0", "--storage", url, "--no-summary", "--require",
            "conv=off"]
    assert main([*base, "--study", "ds", "--disturbance-scale", "2", "--export", str(out)]) == 0
    assert main([*base, "--study", "ds1", "--export", str(tmp_path / "ds1.yaml")]) == 0
    capsys.readouterr()
    s = load(url, "ds")
    assert s.user_attrs["config"]["disturbance_scale"] == 2.0
    assert read_tuned(out)["disturbance_scale"] == 2.0
    # honoured: the baseline (trial 0, default gains) scores differently under twice the disturbance
    assert s.trials[0].value != pytest.approx(load(url, "ds1").trials[0].value, rel=1e-6)

    r = run_cli([*base, "--study", "ds", "--disturbance-scale", "1", "--export", str(out)], cli_env, tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "disturbance_scale" in r.stderr and "Traceback" not in r.stderr
    assert len(load(url, "ds").trials) == 2


def test_study_from_before_requirements_is_refused(tmp_path, cli_env, capsys):
    url = journal(tmp_path)
    cc = Problem(scenarios=(2,)).config()
    assert "requirements" in cc
    storage = open_storage(url)
    old = optuna.create_study(study_name="old", storage=storage)
    old.set_user_attr("config", {k: v for k, v in cc.items() if k != "requirements"})
    new = optuna.create_study(study_name="new", storage=storage)
    new.set_user_attr("config", cc)
    args = ["--scenario", "2", "--trials", "1", "--storage", url, "--no-summary"]

    r = run_cli([*args, "--study", "old", "--export", str(tmp_path / "old.yaml")], cli_env, tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "requirements" in r.stderr and "Traceback" not in r.stderr
    assert len(load(url, "old").trials) == 0
    assert not (tmp_path / "old.yaml").exists()
    # control: the same config with the requirements key is accepted
    assert main([*args, "--study", "new", "--export", str(tmp_path / "new.yaml")]) == 0
    capsys.readouterr()
    assert len(load(url, "new").trials) == 1
    # and a resumed study with another stated requirement is another objective
    with pytest.raises(ValueError, match="requirements"):
        main([*args, "--study", "new", "--require", "rms<=0.2mrad", "--export", str(tmp_path / "new.yaml")])


# ---------------------------------------------------------------- 9. robust
def test_robust_trials_carry_the_constraints(tmp_path, capsys):
    url = journal(tmp_path)
    assert main(["--scenario", "2", "--robust", "2", "--trials", "3", "--seed", "0", "--storage", url,
                 "--study", "rob", "--export", str(tmp_path / "rob.yaml"), "--no-summary"]) == 0
    capsys.readouterr()
    done = complete(load(url, "rob"))
    assert done
    for t in done:
        keys = set(named(t))
        assert {f"s2_{m}_{j}" for m in ("rms", "peak") for j in (1, 2, 3)} <= keys, keys
        assert all(k.startswith("s2_") for k in keys)
        assert t.user_attrs["feasible"] == is_feasible(t)
    assert done[0].user_attrs.get("baseline") is True and is_feasible(done[0])


def test_a_chatter_requirement_is_checked_on_a_dense_run():
    """chatter has no default; stated, it becomes a constraint per joint, read from the trial's own run."""
    from tuning.objective import Objective
    from tuning.requirements import parse_requirement

    loose = Objective("bsmc", (2,), requirements=(parse_requirement("chatter<=1e9"),))
    tight = Objective("bsmc", (2,), requirements=(parse_requirement("chatter_2<=1e-3"),))
    ev_loose, ev_tight = loose.evaluate(loose.default_gains), tight.evaluate(tight.default_gains)
    assert {f"s2_chatter_{j}" for j in (1, 2, 3)} <= set(ev_loose.constraints)
    assert ev_loose.feasible
    assert set(k for k in ev_tight.constraints if "chatter" in k) == {"s2_chatter_2"}
    assert ev_tight.constraints["s2_chatter_2"] > 0 and not ev_tight.feasible  # the defaults chatter far more
