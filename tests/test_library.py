"""The Python API as a script uses it (the library issue's acceptance): tune scenario 2 in memory, read the verdict,
simulate the gains, save the YAML; nothing printed, no file written, no global state changed, during the call as
well as after; and the saved YAML replays to the same verdict in `studies.simulate`."""

import os
import signal
import threading
import warnings

import numpy as np
import optuna
import pandas as pd
import pytest
from test_simulate_cli import close, printed_verdict
from tqdm import tqdm

from controllers import BSMCGains, simulate
from studies.simulate import main as simulate_main
from tuning import GracefulStop, Problem, TuningResult, tune
from tuning.objective import scenario_metrics


def global_state():
    return (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM), optuna.logging.get_verbosity(),
            tqdm.monitor_interval, list(warnings.filters), os.getcwd())


def test_tune_and_simulate_from_a_script_leave_no_trace(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    before = global_state()
    during = []
    res = tune(Problem(controller="bsmc", scenarios=(2,)), n_trials=60, seed=1,
               callbacks=[lambda study, trial: during.append(global_state())])
    assert isinstance(res, TuningResult) and isinstance(res.verdict, pd.DataFrame)
    run = simulate("bsmc", res.gains, scenario=2)
    head = run.to_pandas().head()
    assert list(tmp_path.iterdir()) == []  # no file written
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)  # nothing printed
    assert len(during) == 60 and all(s == before for s in during) and global_state() == before

    # what the result holds, against the study itself
    assert res.feasible and isinstance(res.gains, BSMCGains)
    p = res.best_trial.params  # the gains are the best trial's parameters, phi fixed at 1
    np.testing.assert_array_equal(res.gains.vector(), [p[f"{g}_{j}"] for g in ("mu", "eta", "c1", "c2")
                                                        for j in (1, 2, 3)] + [1.0])
    feasible = [t for t in res.study.trials if t.state == optuna.trial.TrialState.COMPLETE
                and all(v <= 0 for k, v in t.constraints.items() if not k.isdigit())]
    assert res.best_trial.value == min(t.value for t in feasible)
    assert res.problem == Problem(controller="bsmc", scenarios=(2,)) and len(res.study.trials) == 60
    v = res.verdict  # data: SI numbers, a unit column, stable column names
    assert list(v.columns) == ["scenario", "metric", "joint", "unit", "value", "baseline", "bound", "verdict"]
    ise = v[v["metric"] == "ise"].iloc[0]
    assert ise["unit"] == "rad^2 s" and ise["value"] == pytest.approx(res.best_trial.value, rel=1e-3)
    assert (v["verdict"] != "violated").all() and any("[" in c for c in res.verdict_table().columns)
    np.testing.assert_allclose(head["t"], np.arange(5) * 1e-3)
    # the trial's own cost (ode, tracked) against this replay (reduced, dense): the same model to ~1e-6
    assert run.cost("ise") == pytest.approx(scenario_metrics(res.best_trial, 2)["cost"], rel=1e-4)

    # the YAML replays to the same verdict
    path = res.save(tmp_path / "g.yaml")
    capfd.readouterr()
    assert simulate_main(["--gains", str(path), "--scenario", "2"]) == 0
    printed = printed_verdict(capfd.readouterr().out)
    rows = {(r["metric"], str(r["joint"])): r for r in res.verdict_rows if r["joint"] != "all"}  # the raw rows
    assert rows and set(rows) <= set(printed)
    for key, r in rows.items():
        assert printed[key]["verdict"] == r["verdict"], key
        assert close(printed[key]["value"], r[f"trial {res.exported.number}"]), key


def test_tune_runs_in_another_thread_and_stops_on_request(capfd):
    """From a thread other than the main one (a notebook's worker, a GUI): a stop the caller owns ends the run
    after the running batch (trials 2 and 3, drawn together: --jobs 2; from a thread the batch is evaluated in
    this process, no helper is forked)."""
    stop = GracefulStop()
    box = {}

    def after(study, trial):
        if trial.number == 2:
            stop.request()

    def job():
        box["res"] = tune(Problem(controller="pd", scenarios=(1,)), n_trials=50, seed=0, stop=stop,
                          callbacks=[after], verdict=False)

    th = threading.Thread(target=job)
    th.start()
    th.join(300)
    res = box["res"]
    assert res.interrupted and not res.aborted and len(res.study.trials) == 4
    assert capfd.readouterr() == ("", "")


def test_several_workers_need_a_storage():
    with pytest.raises(ValueError, match=r"^workers: "):
        tune(Problem(controller="pd", scenarios=(1,)), n_trials=2, workers=2)
    with pytest.raises(ValueError, match=r"^n_trials: "):
        tune(Problem(controller="pd", scenarios=(1,)), n_trials=-1)


@pytest.mark.parametrize("kw, said, flag_said", [
    ({"n_trials": -1}, "n_trials: expected 0 or more", "--trials: expected 0 or more"),
    ({"refine_time": 5.0}, "refine_time: only with refine", "--refine-time: only with --refine"),
    ({"refine": 1, "timeout": 10.0, "refine_time": 10.0}, "refine_time: expected less than timeout",
     "--refine-time: expected less than --timeout"),
    ({"storage": "redis://x"}, "storage: unsupported URL", "--storage: unsupported URL"),
    ({"sampler": "grid"}, "sampler: expected one of", None),  # argparse's choices refuse it on the command line
])
def test_the_library_names_its_arguments_and_the_command_its_flags(kw, said, flag_said, capsys):
    """tune's errors name its own arguments, never a flag; tuning.search says the same error with its flags."""
    from tuning.search import main

    problem = Problem(controller="pd", scenarios=(1,))
    with pytest.raises(ValueError) as exc:
        tune(problem, **kw)
    assert str(exc.value).startswith(said) and "--" not in str(exc.value), str(exc.value)
    flags = {"n_trials": "--trials", "refine_time": "--refine-time", "refine": "--refine", "timeout": "--timeout",
             "storage": "--storage", "sampler": "--sampler"}
    if flag_said is None:
        return
    argv = ["--scenario", "1", "--controller", "pd"]
    for k, v in kw.items():
        argv += [flags[k], str(v if not isinstance(v, float) else f"{v:g}")]
    with pytest.raises(ValueError) as cli_exc:
        main(argv)
    assert str(cli_exc.value).startswith(flag_said), str(cli_exc.value)


def test_a_problem_takes_a_registered_controller_class_and_refuses_an_unregistered_one():
    from controllers import Controller, get_controller

    bsmc = get_controller("bsmc")
    assert Problem(controller=bsmc, scenarios=(2,)) == Problem(controller="bsmc", scenarios=(2,))

    class Mine(bsmc):  # not registered: a study could not find it by name
        name = "mine"

    with pytest.raises(ValueError, match=r"^controller: .*not registered.*register=True"):
        Problem(controller=Mine, scenarios=(2,))
    assert issubclass(Mine, Controller)


def test_a_callback_stops_the_run_with_study_stop_as_under_optimize():
    """study.stop() in a callback ends the run after the running batch (trials 2 and 3, drawn and run together:
    jobs=2), as under Optuna's optimize after the running trial; with jobs=1 after trial 2."""
    seen = []

    def cb(study, trial):
        seen.append(trial.number)
        if trial.number == 2:
            study.stop()

    res = tune(Problem(controller="pd", scenarios=(1,), duration=2.0), n_trials=10, seed=1, callbacks=[cb],
               verdict=False)
    assert seen == [0, 1, 2, 3] and len(res.study.trials) == 4 and res.interrupted
    seen.clear()
    res = tune(Problem(controller="pd", scenarios=(1,), duration=2.0), n_trials=10, seed=1, callbacks=[cb],
               verdict=False, jobs=1)
    assert seen == [0, 1, 2] and len(res.study.trials) == 3 and res.interrupted


def test_jobs_in_several_threads_at_once_give_the_trials_they_give_alone():
    """Each thread builds its own loops, JIT-compiling them at the same time as the others. The build used to
    change the process's working folder, where CasADi writes the generated C source: two threads then compiled
    each other's source (wrong values, NaN warnings, crashes). Now each build writes in its own folder."""
    problems = {1: Problem(controller="pd", scenarios=(1,), duration=2.0),
                2: Problem(controller="pd", scenarios=(1,), duration=2.5),
                3: Problem(controller="bsp", scenarios=(1,), duration=2.0)}
    together: dict = {}

    def job(seed: int) -> None:
        try:
            res = tune(problems[seed], n_trials=6, seed=seed, verdict=False)
            together[seed] = [t.values for t in res.study.trials]
        except BaseException as exc:  # noqa: BLE001 (reported below)
            together[seed] = exc

    threads = [threading.Thread(target=job, args=(s,)) for s in problems]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for seed, p in problems.items():
        alone = [t.values for t in tune(p, n_trials=6, seed=seed, verdict=False).study.trials]
        assert together[seed] == alone, seed
