import math

import numpy as np
import optuna
import pytest
from checks import assert_png
from oracles import best_feasible, complete, is_feasible

from controllers import CONTROLLERS
from model.scenarios import get_scenario
from studies.compare import controller_runs
from studies.robust import main as robust_main
from tuning.gains_io import load_gains
from tuning.objective import Objective, scenario_metrics
from tuning.robust import aggregate, draws
from tuning.search import main as search
from tuning.storage import open_storage


def test_draws_same_seed_same_draws_other_seed_other():
    a, b, c = draws(5, 1), draws(5, 1), draws(5, 2)
    assert a == b and a != c
    assert all(0.0 <= d.m_load <= 0.6 for d in a)
    assert len({d.noise_seed for d in a}) == 5


def worst_share_mean(x, alpha: float) -> float:
    """The README's CVaR: the mean of the worst (1 - alpha) share of the K draws, as whole draws (at least
    one, a share that is not a whole number of draws rounded up), taken from the top of the list."""
    k = max(1, math.ceil(round((1.0 - alpha) * len(x), 9)))
    return float(np.mean(sorted(x, reverse=True)[:k]))


def test_aggregate_mean_and_cvar():
    x = [1.0, 2.0, 3.0, 4.0, 10.0]
    assert aggregate(x, None) == pytest.approx(4.0)
    assert aggregate(x, 0.8) == 10.0  # the worst 20 %
    assert aggregate(x, 0.6) == pytest.approx(7.0)  # the worst 40 %
    # against the definition on random costs (unsorted, with ties), shares that are and are not whole draws
    rng = np.random.default_rng(3)
    for k in (1, 2, 3, 4, 5, 7, 10, 20):
        for alpha in (0.05, 0.1, 0.25, 0.5, 0.6, 0.8, 0.9, 0.95):
            for c in (list(rng.uniform(0.0, 9.0, k)), list(0.5 * rng.integers(1, 4, k))):
                assert aggregate(c, alpha) == pytest.approx(worst_share_mean(c, alpha), rel=1e-13), (k, alpha, c)
                assert aggregate(c, None) == pytest.approx(float(np.mean(c)), rel=1e-13)


def test_robust_objective_uses_common_random_numbers(loop_for):
    obj = Objective("bsmc-lyap", (4,), robust=3, robust_seed=7, duration=2.0)
    a = [sc.drive.m_load for sc in obj.scenario_draws(4)]
    b = [sc.drive.m_load for sc in Objective("bsmc-lyap", (4,), robust=3, robust_seed=7).scenario_draws(4)]
    assert a == b and len(set(a)) == 3
    ev1, ev2 = obj.evaluate(obj.default_gains), obj.evaluate(obj.default_gains)
    assert ev1.per_scenario == ev2.per_scenario  # same draws, same numbers
    # each draw's ISE from a run of its own (scenario 4 with the draw's payload, phase and noise seed), then
    # the mean and the mean of the worst half (alpha = 0.5 of 3 draws: the worst 2) with numpy
    scs = [d.apply(get_scenario(4)) for d in draws(3, 7)]
    assert scs == obj.scenario_draws(4)
    g = obj.default_gains
    per_draw = [float(np.sum(loop_for("bsmc-lyap", sc).run(g, scenario=sc, duration=2.0).ise)) for sc in scs]
    assert ev1.per_scenario[4] == pytest.approx(np.mean(per_draw), rel=1e-9)
    worst2 = float(np.mean(np.sort(per_draw)[-2:]))
    assert worst2 > np.mean(per_draw) * (1 + 1e-6)  # the draws differ, so mean and CVaR can be told apart
    cvar = Objective("bsmc-lyap", (4,), robust=3, robust_seed=7, robust_cvar=0.5, duration=2.0)
    assert cvar.evaluate(g).per_scenario[4] == pytest.approx(worst2, rel=1e-9)


def test_robust_search_records_the_draws(tmp_path):
    url = f"journal:{tmp_path / 'j.log'}"
    out = tmp_path / "r.yaml"
    # --max-torque 200: scenario 4's own peak bound is the drive's 30 N m, which bsmc-lyap's defaults (121 N m)
    # break, so no trial could be feasible and nothing would be exported under r.yaml
    rc = search(["--scenario", "4", "--controller", "bsmc-lyap", "--robust", "2", "--robust-cvar", "0.5",
                 "--trials", "3", "--seed", "3", "--max-torque", "200", "--storage", url, "--study", "r",
                 "--export", str(out), "--no-summary"])
    assert rc == 0
    st = optuna.load_study(study_name="r", storage=open_storage(url))
    assert len(st.trials) == 3
    gf = load_gains(out)
    assert gf.tuned["robust"] == {"draws": 2, "cvar": 0.5, "seed": 3, "common_random_numbers": True}
    best = best_feasible(complete(st))  # the exported trial is the best feasible one
    assert gf.tuned["trial"] == best.number
    assert best.value == pytest.approx(gf.tuned["value"], rel=1e-12)
    assert gf.tuned["per_scenario"] == {4: pytest.approx(scenario_metrics(best, 4)["value"], rel=1e-12)}


def test_robust_study_writes_table_csv_and_png(tmp_path, capsys):
    assert robust_main(["--controller", "bsmc-lyap", "--samples", "3", "--seed", "1", "--duration", "2",
                        "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "q05" in out and "q95" in out
    assert len(list(tmp_path.glob("*.csv"))) == 2
    (png,) = tmp_path.glob("*.png")
    assert_png(png)


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_every_controller_in_scenarios_3_and_4_through_every_command(name, tmp_path):
    url = f"journal:{tmp_path / 'j.log'}"
    # peak=off: the drive's 30 N m is below most defaults' t = 0 command, so the baseline (trial 0, the default
    # gains) meets what is left (no worse than itself) and the outcome is known: a feasible trial, exit 0
    rc = search(["--scenario", "3", "4", "--controller", name, "--trials", "2", "--seed", "0", "--require",
                 "peak=off", "--storage", url, "--study", "c", "--export", str(tmp_path / "c.yaml"), "--no-summary"])
    st = optuna.load_study(study_name="c", storage=open_storage(url))
    done = complete(st)  # trial 1 may fail (bsmc: a diverging sampled loop), which the search survives
    assert len(st.trials) == 2 and done[0].number == 0 and is_feasible(done[0]), done[0].constraints
    assert rc == 0
    assert load_gains(tmp_path / "c.yaml").controller == name
    # studies.compare's runs (studies.simulate's simulate()): the defaults and the exported gains, both scenarios
    long, runs = controller_runs([name], [3, 4], [str(tmp_path / "c.yaml")], duration=1.0)
    assert set(long["scenario"]) == {3, 4} and set(long["gains"]) == {"default", "c"}
    assert len(runs) == 4 and all(np.all(np.isfinite(r.theta)) for r in runs.values())
