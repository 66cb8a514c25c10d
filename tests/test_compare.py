import math
import re

import numpy as np
import optuna
import pandas as pd
import pytest
from checks import assert_png
from optuna.trial import TrialState
from oracles import best_feasible, complete, is_feasible

from controllers import PDGains
from studies.compare import controller_runs, main, mark_best, wide_summary
from studies.simulate import simulate
from tuning.cli import run_cli
from tuning.gains_io import GainsFile
from tuning.storage import open_storage
from tuning.study_table import study_row


@pytest.fixture(scope="module")
def pd_yaml(tmp_path_factory):
    p = tmp_path_factory.mktemp("g") / "pd-soft.yaml"
    GainsFile("pd", PDGains(kp=(400.0,) * 3, kd=(80.0,) * 3)).write(p)
    return str(p)


def test_long_table_columns_and_rows(pd_yaml):
    long, runs = controller_runs(["pd", "bsmc"], [1, 2], [pd_yaml], duration=2.0)
    metric_cols = list(simulate("pd", 1, duration=2.0).metrics().columns)
    assert list(long.columns[:4]) == ["controller", "gains", "scenario", "joint"]
    assert set(metric_cols) <= set(long.columns)
    keys = long[["controller", "gains", "scenario"]].drop_duplicates()
    assert len(keys) == 3 * 2 and len(long) == 3 * 2 * 3
    assert set(keys.itertuples(index=False, name=None)) == {
        ("pd", "default", 1), ("pd", "default", 2), ("bsmc", "default", 1), ("bsmc", "default", 2),
        ("pd", "pd-soft", 1), ("pd", "pd-soft", 2)}
    wide = wide_summary(long)
    assert len(wide) == 3 and "s2 ise" in wide.columns and "s1 conv3 [s]" in wide.columns


def test_metrics_equal_an_independent_run(pd_yaml, loops):
    long, _ = controller_runs(["pd"], [2], [pd_yaml], duration=2.0)
    got = long[long.gains == "pd-soft"].sort_values("joint").reset_index(drop=True)
    # the same run built directly: the loop, the gains from the file's numbers, scenario 2 from home, 1 ms grid
    res = loops["pd"].run(PDGains(kp=(400.0,) * 3, kd=(80.0,) * 3), scenario=2, duration=2.0, dt=1e-3)
    ref = res.metrics()
    for col in ref.columns:
        if col in ("controller", "scenario", "joint"):
            continue
        np.testing.assert_allclose(got[col].to_numpy(float), ref[col].to_numpy(float), rtol=1e-9, atol=1e-15,
                                   equal_nan=True, err_msg=col)
    # and the metric definitions, from the dense arrays: ISE (trapezoid on 1 ms), peak |tau_cmd| with t = 0,
    # convergence = the grid time after the last sample outside 2 mrad, RMS of e1 over t >= 1 s
    e = res.err
    trapezoid = np.sum(0.5 * (e[1:] ** 2 + e[:-1] ** 2) * np.diff(res.t)[:, None], axis=0)
    np.testing.assert_allclose(got["ise"], trapezoid, rtol=1e-4)
    np.testing.assert_allclose(got["peak_tau"], np.max(np.abs(res.tau_cmd), axis=0), rtol=1e-12)
    for j in range(3):
        outside = np.flatnonzero(np.abs(e[:, j]) >= 2e-3)
        assert got["convergence_time"][j] == pytest.approx(res.t[outside[-1] + 1], abs=1e-12)
        late = res.t >= 1.0 - 1e-12
        assert got["rms_err_after_1s"][j] == pytest.approx(np.sqrt(np.mean(e[late, j] ** 2)), rel=1e-12)
    # the file's gains were used: the default gains give other numbers
    default = long[long.gains == "default"].sort_values("joint")
    assert np.all(np.abs(default["ise"].to_numpy() - got["ise"].to_numpy()) > 1e-3 * got["ise"].to_numpy())


def test_study_table_counts_a_synthetic_study(tmp_path):
    storage = open_storage(f"journal:{tmp_path / 'j.log'}")
    st = optuna.create_study(study_name="syn", storage=storage)
    st.set_user_attr("config", {"controller": "pd", "scenarios": [1], "cost": "ise"})
    st.set_user_attr("sampler", "random")
    values = [5.0, 4.0, None, 2.0, None, 1.0, 1.005, "prune", 0.5]
    for i, v in enumerate(values):
        t = st.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
        if i == 0:
            t.set_user_attr("baseline", True)
        t.set_constraint("torque", 0.25 if i == 8 else 0.0)  # trial 8 scores best but breaks its constraint
        if v is None:
            st.tell(t, state=TrialState.FAIL)
        elif v == "prune":
            st.tell(t, state=TrialState.PRUNED)
        else:
            st.tell(t, v)
    row = study_row(st)
    assert (row["complete"], row["failed"], row["pruned"]) == (6, 2, 1)
    assert row["best"] == 1.0 and row["best trial"] == 5
    assert row["trials to 1%"] == 6  # trial 5 is the first within 1 % of 1.0
    assert row["baseline"] == 5.0 and row["improvement [%]"] == pytest.approx(80.0)
    assert row["sampler"] == "random" and row["controller"] == "pd"


def test_compare_writes_tables_and_pngs(tmp_path, pd_yaml, capsys):
    url = f"journal:{tmp_path / 'j.log'}"
    from tuning.search import main as search

    assert search(["--scenario", "1", "--controller", "pd", "--trials", "6", "--storage", url, "--study", "s",
                   "--export", str(tmp_path / "s.yaml"), "--no-summary"]) == 0
    out = tmp_path / "cmp"
    assert main(["--controllers", "pd", "bsp", "--scenarios", "1", "--gains", pd_yaml, str(tmp_path / "s.yaml"),
                 "--storage", url, "--studies", "s", "--out", str(out), "--duration", "2"]) == 0
    printed = capsys.readouterr().out
    assert "study table" in printed
    for f in ["controllers.csv", "controllers.md", "controllers_long.csv", "studies.csv", "studies.md"]:
        assert (out / f).stat().st_size > 100, f
    for f in ["errors_s1.png", "histories.png", "importance_s.png"]:
        assert_png(out / f)
    table = pd.read_csv(out / "studies.csv")
    assert table.loc[0, "complete"] + table.loc[0, "failed"] == 6
    best = best_feasible(complete(optuna.load_study(study_name="s", storage=open_storage(url))))
    assert table.loc[0, "best trial"] == best.number and table.loc[0, "best"] == pytest.approx(best.value, rel=1e-12)
    # the stars: in each metric column, on the rows holding the column's least value
    shown = pd.read_csv(out / "controllers.csv", dtype=str)
    n_starred = check_stars(shown, pd.read_csv(out / "controllers_long.csv"))
    assert n_starred >= 8  # one per column at least: s1 ise, conv1-3, rms, peak, chatter, chatter cmd
    # the printed table is the same one: as many stars, and the starred cells' text as in the CSV
    head = printed.index("controller table")
    block = printed[head:printed.index("study table")]
    assert block.count(" *") == n_starred
    for cell in (v for col in shown.columns[2:] for v in shown[col].dropna() if v.endswith(" *")):
        assert cell in block, cell


# The wide table's columns from the long table, by the definitions of the README's compare command: per gain
# set and scenario, ISE summed over the joints, each joint's convergence time, the worst joint's RMS after 1 s in
# mrad, the worst joint's peak, the mean chattering (applied, commanded).
WIDE_COLUMNS = {
    "ise": lambda g: g["ise"].sum(),
    "conv1 [s]": lambda g: g.loc[g.joint == 1, "convergence_time"].iloc[0],
    "conv2 [s]": lambda g: g.loc[g.joint == 2, "convergence_time"].iloc[0],
    "conv3 [s]": lambda g: g.loc[g.joint == 3, "convergence_time"].iloc[0],
    "rms [mrad]": lambda g: 1e3 * g["rms_err_after_1s"].max(),
    "peak [N m]": lambda g: g["peak_tau"].max(),
    "chatter [N m/s]": lambda g: g["chattering"].mean(),
    "chatter cmd [N m/s]": lambda g: g["chattering_cmd"].mean(),
}


def check_stars(shown: pd.DataFrame, long: pd.DataFrame) -> int:
    """Every metric column of `shown` (the written controller table, as text) has its star(s) exactly on the
    row(s) whose value, recomputed from the long table, is the column's least (NaN, 'never', is never least),
    and the starred text is the least of the column's printed numbers. Returns the number of stars."""
    n = 0
    rows = list(zip(shown["controller"], shown["gains"], strict=True))
    for col in shown.columns[2:]:
        cells = shown[col].fillna("").tolist()
        starred = {i for i, c in enumerate(cells) if c.endswith(" *")}
        if not re.fullmatch(r"s\d+ .+", col):  # requirements, fair's limit column: no metric, no star
            assert not starred, col
            continue
        scenario, metric = col.split(" ", 1)
        raw = np.array([WIDE_COLUMNS[metric](long[(long.controller == c) & (long.gains == g)
                                                  & (long.scenario == int(scenario[1:]))]) for c, g in rows], float)
        finite = np.isfinite(raw)
        assert [c == "never" for c in cells] == list(~finite), (col, cells)
        if not finite.any():
            assert not starred, col
            continue
        least = np.min(raw[finite])
        assert starred == set(np.flatnonzero(finite & (raw == least))), (col, cells, raw)
        printed = np.array([float(c.removesuffix(" *")) if c != "never" else math.inf for c in cells])
        for i in starred:
            assert printed[i] == np.min(printed), (col, cells)
            assert printed[i] == pytest.approx(least, rel=5e-4)  # its 4 significant digits
        n += len(starred)
    return n


def test_star_check_catches_a_misplaced_star(tmp_path):
    """check_stars on a table from controller_runs, then with one star moved: the check must fail."""
    long, _ = controller_runs(["pd", "bsp"], [1], [], duration=1.5)
    shown = mark_best(wide_summary(long)).astype(str)
    long.to_csv(tmp_path / "long.csv", index=False)
    long = pd.read_csv(tmp_path / "long.csv")
    assert check_stars(shown, long) >= 8
    col = "s1 ise"
    i = [k for k, v in enumerate(shown[col]) if v.endswith(" *")][0]
    moved = shown.copy()
    moved.loc[i, col] = moved.loc[i, col].removesuffix(" *")
    moved.loc[1 - i, col] = moved.loc[1 - i, col] + " *"
    with pytest.raises(AssertionError):
        check_stars(moved, long)


def test_error_cases_exit_2(tmp_path, pd_yaml, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    work = sorted(tmp_path.iterdir())

    def bad(args, needle):
        assert run_cli(main, args) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1 and err.startswith("error: "), err  # one line
        assert sorted(tmp_path.iterdir()) == work  # nothing created (no storage, no runs/compare)

    url = f"journal:{tmp_path / 'j.log'}"
    bad(["--storage", url, "--studies", "nope"], "does not exist")  # a reading command creates no storage
    storage = open_storage(url)
    optuna.create_study(study_name="only", storage=storage)
    work = sorted(tmp_path.iterdir())
    bad(["--storage", url, "--studies", "nope"], "no study 'nope'")
    bad(["--controllers", "bsmc", "--gains", pd_yaml], "not in --controllers")
    empty = f"journal:{tmp_path / 'empty.log'}"
    open_storage(empty)  # creates an empty journal
    work = sorted(tmp_path.iterdir())
    bad(["--storage", empty, "--all-studies"], "holds no study")


def test_fair_runs_all_controllers_under_one_limit(tmp_path, capsys):
    from studies.fair import main as fair

    rc = fair(["--scenarios", "1", "--trials", "4", "--seed", "0", "--controllers", "bsp", "bsmc-lyap",
               "--storage", f"journal:{tmp_path / 'f.log'}", "--out", str(tmp_path / "fair"), "--max-torque", "60"])
    out = capsys.readouterr().out
    assert "peak > 60 N m" in out and "BREAKS" in out  # bsmc-lyap's defaults ask for 121 N m
    # the outcome, from the stored trials: bsp's defaults (trial 0) command 42 N m, so bsp is feasible whatever
    # the sampler does; bsmc-lyap's (121 N m) are not, and with seed 0 a sampled trial (trial 1) meets the limit.
    # Every controller then has gains: exit 0
    storage = open_storage(f"journal:{tmp_path / 'f.log'}")
    feasible = {c: [t.number for t in complete(optuna.load_study(study_name=f"fair-{c}-s1-ise-max60-seed0",
                                                                  storage=storage)) if is_feasible(t)]
                for c in ("bsp", "bsmc-lyap")}
    assert 0 in feasible["bsp"] and 0 not in feasible["bsmc-lyap"] and feasible["bsmc-lyap"], feasible
    assert rc == 0
    shown = pd.read_csv(tmp_path / "fair" / "fair.csv", dtype=str)
    long = pd.read_csv(tmp_path / "fair" / "fair_long.csv")
    assert len(shown) == 4  # two defaults, two tuned
    # BREAKS exactly where the row's peak |tau_cmd| (from the long table) is above the limit
    peak = [long[(long.controller == c) & (long.gains == g)]["peak_tau"].max()
            for c, g in zip(shown["controller"], shown["gains"], strict=True)]
    assert shown["peak > 60 N m"].tolist() == ["BREAKS" if v > 60 else "ok" for v in peak]
    assert shown["peak > 60 N m"].tolist().count("BREAKS") == 1
    check_stars(shown, long)


# ---------------------------------------------------------------- fair over seeds: statistics and median seeds
def _wide(rows):
    """A controller table as fair builds it: controller, gains, then numeric metric columns."""
    return pd.DataFrame([{"controller": c, "gains": g, "ise": v, "conv": t} for c, g, v, t in rows])


def test_fair_rankings_call_an_order_significant_only_without_overlap():
    from studies.fair import rankings

    wide = _wide([("a", "default", 9.0, 0.1),  # defaults take no part in the ranking
                  ("a", "s1", 1.0, 0.3), ("a", "s2", 2.0, 0.2), ("a", "s3", 3.0, 0.4),
                  ("b", "s1", 4.0, 0.5), ("b", "s2", 5.0, float("nan")), ("b", "s3", 6.0, 0.6),
                  ("c", "s1", 5.5, 0.1), ("c", "s2", 7.0, 0.1), ("c", "s3", 8.0, 0.1)])
    lines = dict(line.split(": ", 1) for line in rankings(wide))
    assert lines["ranking by ise"] == "a < b ~ c"  # a's max 3 < b's min 4; b's max 6 >= c's min 5.5
    # NaN (never converged) counts as the worst: b's median is then 0.6 and its max infinite
    assert lines["ranking by conv"] == "c < a < b"


def test_fair_seed_spread_shows_median_and_range_with_never():
    from studies.fair import seed_spread

    wide = _wide([("a", "default", 9.0, 0.1), ("a", "s1", 1.0, float("nan")), ("a", "s2", 3.0, 0.2),
                  ("a", "s3", 2.0, float("nan"))])
    row = seed_spread(wide).iloc[0]
    assert row["seeds"] == 3 and row["ise"] == "2 (1-3)"
    assert row["conv"] == "never (0.2-never)"


def test_fair_copies_the_median_seed_under_its_own_name(tmp_path):
    from studies.fair import copy_median_seeds

    src = tmp_path / "out"
    src.mkdir()
    files = {}
    for c in ("bsmc", "bsmc-lyap"):
        for seed in (1, 2, 3, 4):
            f = src / f"fair-{c}-s1-2-ise-max30-seed{seed}.yaml"
            f.write_text(f"{c} {seed}\n")
            files[c, seed] = f
    med = src / "median"
    med.mkdir()
    (med / "fair-bsmc-s1-2-ise-max30-seed9.yaml").write_text("an earlier run\n")  # replaced
    keep = med / "notes.yaml"
    keep.write_text("the user's\n")  # not the tool's: kept
    values = {"bsmc": [(0.4, 1, files["bsmc", 1]), (0.1, 2, files["bsmc", 2]), (0.3, 3, files["bsmc", 3]),
                       (0.2, 4, files["bsmc", 4])],
              "bsmc-lyap": [(0.5, 1, files["bsmc-lyap", 1]), (0.6, 2, files["bsmc-lyap", 2]),
                            (0.7, 3, files["bsmc-lyap", 3])]}
    paths = copy_median_seeds(values, med)
    # bsmc: objectives 0.1 0.2 0.3 0.4 -> the lower median, 0.2 (seed 4); bsmc-lyap: 0.6 (seed 2)
    assert [p.name for p in paths] == ["fair-bsmc-s1-2-ise-max30-seed4.yaml",
                                       "fair-bsmc-lyap-s1-2-ise-max30-seed2.yaml"]
    assert paths[0].read_text() == "bsmc 4\n" and paths[1].read_text() == "bsmc-lyap 2\n"
    assert sorted(p.name for p in med.iterdir()) == sorted([*(p.name for p in paths), "notes.yaml"])
    # a second run of bsmc alone leaves bsmc-lyap's median in place
    copy_median_seeds({"bsmc": [(0.1, 2, files["bsmc", 2])]}, med)
    assert sorted(p.name for p in med.iterdir()) == sorted(["fair-bsmc-s1-2-ise-max30-seed2.yaml",
                                                            "fair-bsmc-lyap-s1-2-ise-max30-seed2.yaml", "notes.yaml"])
