"""The README's headline commands, `studies.seeds` and `studies.bench`, on a small case: every printed figure
against a computation of its own.

seeds: each row from an independent 1 ms replay of the gains the seed exported (read from `--out`), the
study's own trials (the best feasible by its raw constraints) and the requirements as the README states
them; the summary lines from numpy's median, min and max of those values. bench: each `name: value` line
against the table it summarises, and each ratio against the medians it divides. No speed is asserted:
only the arithmetic between printed numbers, each read as the interval its printed digits stand for.
"""

from __future__ import annotations

import contextlib
import io
import math
import re

import numpy as np
import optuna
import pytest
import yaml
from optuna.trial import TrialState

from controllers import CONTROLLERS, get_controller
from model.errors import InputError
from model.scenarios import get_scenario
from studies import bench, seeds
from tuning.space import SPACES, param_name
from tuning.storage import open_storage

NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?|inf|nan"


# ---------------------------------------------------------------- reading printed numbers
def g4(text: str) -> tuple[float, float]:
    """The interval a `%.4g` figure stands for (tuning/tables.py cell): 4 significant digits, trailing zeros
    dropped, so the unit of the last digit follows from the magnitude, not from the digits shown."""
    v = float(text)
    if v == 0 or not math.isfinite(v):
        return v, v
    half = 0.5 * 10.0 ** (math.floor(math.log10(abs(v))) - 3)
    return v - half, v + half


def fixed(text: str) -> tuple[float, float]:
    """The interval a `%.Nf` figure stands for."""
    decimals = len(text.split(".")[1]) if "." in text else 0
    v, half = float(text), 0.5 * 10.0 ** -decimals
    return v - half, v + half


def stands_for(interval: tuple[float, float], value: float, what: str) -> None:
    lo, hi = interval
    slack = 1e-9 * max(abs(value), 1e-300)  # a replay may differ from the command's in the last bits
    assert lo - slack <= value <= hi + slack, f"{what}: printed [{lo:.6g}, {hi:.6g}], computed {value:.10g}"


def ratio(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    """a / b for positive intervals."""
    assert a[0] > 0 and b[0] > 0, (a, b)
    return a[0] / b[1], a[1] / b[0]


def overlap(a: tuple[float, float], b: tuple[float, float], what: str) -> None:
    assert a[0] <= b[1] and b[0] <= a[1], f"{what}: [{a[0]:.6g}, {a[1]:.6g}] and [{b[0]:.6g}, {b[1]:.6g}] disagree"


def read_table(lines: list[str], columns: list[str]) -> list[dict[str, str]]:
    """The rows of a format_table block (pandas to_string, index off): the header names and the cells are
    right-aligned alike, so each column ends where its name ends and starts after the previous one."""
    head, *body = lines
    assert head.split() == " ".join(columns).split(), f"header {head!r}, expected the columns {columns}"
    ends, pos = [], 0
    for c in columns:
        pos = head.index(c, pos) + len(c)
        ends.append(pos)
    rows = []
    for line in body:
        row = {c: line[s:e].strip() for c, s, e in zip(columns, [0] + ends[:-1], ends, strict=True)}
        assert all(row.values()) and len(line.rstrip()) <= ends[-1], f"row {line!r} does not fit {columns}"
        rows.append(row)
    return rows


def run_main(main, argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        rc = main(argv)
    return rc, out.getvalue()


# ---------------------------------------------------------------- studies.seeds
# Scenario 1, BSMC, 6 trials: seed 1 finds nothing that meets `conv_1 <= 0.1 s` (the paper's gains take
# 0.114 s), seeds 3 and 5 do, at different costs; the IAE cost makes the ise column the extra replay's.
SEEDS = (1, 3, 5)
STATED_CONV_1 = 0.1  # s
SEEDS_ARGV = ["--scenario", "1", "--controller", "bsmc", "--seeds", "1,3,5", "--trials", "6", "--cost", "iae",
              "--require", "peak=off", "--require", f"s1:conv_1<={STATED_CONV_1}"]
SEED_COLUMNS = ["seed", "ise [rad^2 s]", "meets every requirement", "cost", "baseline cost", "worst conv [s]",
                "baseline worst conv [s]", "worst rms [mrad]", "baseline worst rms [mrad]", "trial", "trials [s]"]


def replay_figures(loop, gains, seed: int) -> dict:
    """ISE, IAE and the per-joint convergence time (2 mrad band, NaN: never) and RMS after 1 s, by numpy on
    the 1 ms output of one run."""
    sc = get_scenario(1, seed=seed)
    r = loop.run(gains, sc, "home", 10.0, dt=1e-3)
    t, e = np.asarray(r.t), np.asarray(r.err)
    conv = []
    for j in range(3):
        outside = np.flatnonzero(~(np.abs(e[:, j]) < 2e-3))
        conv.append(t[0] if outside.size == 0 else t[outside[-1] + 1] if outside[-1] + 1 < len(t) else np.nan)
    late = t >= 1.0 - 1e-9
    return {"ise": float(np.sum(r.ise)), "iae": float(np.sum(r.iae)), "conv": np.array(conv),
            "rms": np.sqrt(np.mean(e[late] ** 2, axis=0))}


def meets(g: dict, base: dict) -> bool:
    """The requirements of SEEDS_ARGV as the README states the defaults: joint 1 converges by 0.1 s (stated),
    joints 2 and 3 no later than the baseline + 1 ms (no bound where it never converges), RMS after 1 s at
    most 1.001 x the baseline's + 1 urad; peak off. A joint that never converges misses its bound."""
    conv_bound = [STATED_CONV_1] + [b + 1e-3 if math.isfinite(b) else math.inf for b in base["conv"][1:]]
    conv_ok = all(not math.isnan(c) and c <= lim + 1e-9 for c, lim in zip(g["conv"], conv_bound, strict=True))
    return conv_ok and bool(np.all(g["rms"] <= 1.001 * base["rms"] + 1e-6))


def worst_conv(conv: np.ndarray) -> float:
    return math.inf if np.isnan(conv).any() else float(conv.max())


@pytest.fixture(scope="module")
def seeds_run(tmp_path_factory, closed_loop):
    """(rc, stdout, expected): the command's output, and per seed what an independent computation gives."""
    out = tmp_path_factory.mktemp("seeds")
    rc, text = run_main(seeds.main, SEEDS_ARGV + ["--out", str(out)])
    loop = closed_loop("bsmc", get_scenario(1).settings.replace(formulation="ode"))  # as the verdict replays
    cls = get_controller("bsmc").gains_cls
    expected = {}
    for seed in SEEDS:
        storage = open_storage(f"journal:{out / f's{seed}.log'}", create=False)
        (name,) = optuna.get_all_study_names(storage)
        trials = optuna.load_study(study_name=name, storage=storage).get_trials(states=(TrialState.COMPLETE,))
        ok = [t for t in trials if t.constraints and all(v <= 0 for k, v in t.constraints.items()
                                                         if not k.isdigit())]
        best = min(ok, key=lambda t: (t.value, t.number)) if ok else None
        base = replay_figures(loop, cls(), seed)
        files = {p.name: p for p in out.glob(f"s{seed}.*yaml")}
        assert len(files) == 1, f"seed {seed}: expected one gains file, found {sorted(files)}"
        (fname, path), = files.items()
        doc = yaml.safe_load(path.read_text())
        gains = cls.from_dict(doc["gains"])
        number = doc["tuned"]["trial"]
        by_number = {t.number: t for t in trials}
        assert number in by_number, f"seed {seed}: {fname} names trial {number}, not a complete trial"
        params = by_number[number].params
        for g in SPACES["bsmc"]:  # the file holds the trial's gains
            assert np.allclose(getattr(gains, g), [params[param_name(g, j)] for j in range(3)], rtol=1e-12), g
        if best is not None:
            assert number == best.number, f"seed {seed}: exported trial {number}, best feasible {best.number}"
        fig = replay_figures(loop, gains, seed)
        yes = best is not None and meets(fig, base)
        assert fname == (f"s{seed}.yaml" if yes else f"s{seed}.infeasible.yaml"), (seed, fname)
        expected[seed] = {"fig": fig, "base": base, "meets": yes, "trial": number}
    return rc, text, expected


def test_seeds_rows_are_what_a_replay_of_each_seeds_gains_gives(seeds_run):
    rc, text, expected = seeds_run
    lines = text.splitlines()
    assert lines[0].startswith("bsmc, scenarios 1, 6 trials per seed with joints, 2 at a time, cost iae;"), lines[0]
    rows = read_table(lines[1:2 + len(SEEDS)], SEED_COLUMNS)
    assert [int(r["seed"]) for r in rows] == list(SEEDS)
    for r in rows:
        x = expected[int(r["seed"])]
        g, b, s = x["fig"], x["base"], f"seed {r['seed']}"
        assert r["meets every requirement"] == ("yes" if x["meets"] else "no"), s
        assert int(r["trial"]) == x["trial"], s
        stands_for(g4(r["ise [rad^2 s]"]), g["ise"], f"{s} ise")
        stands_for(g4(r["cost"]), g["iae"], f"{s} cost (iae)")
        stands_for(g4(r["baseline cost"]), b["iae"], f"{s} baseline cost")
        stands_for(g4(r["worst conv [s]"]), worst_conv(g["conv"]), f"{s} worst conv")
        stands_for(g4(r["baseline worst conv [s]"]), worst_conv(b["conv"]), f"{s} baseline worst conv")
        stands_for(g4(r["worst rms [mrad]"]), 1e3 * g["rms"].max(), f"{s} worst rms")
        stands_for(g4(r["baseline worst rms [mrad]"]), 1e3 * b["rms"].max(), f"{s} baseline worst rms")
    # the case is one that can tell rows apart: a miss and two distinct tuned sets
    assert [x["meets"] for x in expected.values()] == [False, True, True], "the case no longer has a miss"
    assert len({round(x["fig"]["ise"], 6) for x in expected.values()}) == len(SEEDS), "seeds share a gain set"
    assert rc == (0 if all(x["meets"] for x in expected.values()) else 1)


def test_seeds_summary_is_the_median_and_range_of_the_replayed_figures(seeds_run):
    _, text, expected = seeds_run
    xs = [expected[s] for s in SEEDS]
    cost = np.array([x["fig"]["iae"] for x in xs])
    base = np.array([x["base"]["iae"] for x in xs])
    m = re.search(rf"^meets every requirement: (\d+) of (\d+); cost median ({NUM}) \(range ({NUM})-({NUM})\) "
                  rf"against the baseline's ({NUM}): ({NUM})x lower at the median \(({NUM})x-({NUM})x\)$", text, re.M)
    assert m, f"no summary line in:\n{text}"
    assert (int(m[1]), int(m[2])) == (sum(x["meets"] for x in xs), len(SEEDS))
    stands_for(g4(m[3]), float(np.median(cost)), "cost median")
    stands_for(g4(m[4]), float(cost.min()), "cost range low")
    stands_for(g4(m[5]), float(cost.max()), "cost range high")
    stands_for(g4(m[6]), float(base[0]), "baseline cost")
    stands_for(fixed(m[7]), float(base[0] / np.median(cost)), "x lower at the median")
    stands_for(fixed(m[8]), float(np.min(base / cost)), "x lower, least")
    stands_for(fixed(m[9]), float(np.max(base / cost)), "x lower, most")
    m = re.search(rf"^medians over the seeds: ise ({NUM}) rad\^2 s, worst joint's convergence ({NUM}) s, "
                  rf"worst joint's rms after 1 s ({NUM}) mrad$", text, re.M)
    assert m, f"no medians line in:\n{text}"
    stands_for(g4(m[1]), float(np.median([x["fig"]["ise"] for x in xs])), "median ise")
    stands_for(g4(m[2]), float(np.median([worst_conv(x["fig"]["conv"]) for x in xs])), "median worst conv")
    stands_for(g4(m[3]), float(np.median([1e3 * x["fig"]["rms"].max() for x in xs])), "median worst rms")


def test_seeds_out_refuses_a_folder_with_a_seeds_storage(tmp_path):
    (tmp_path / "s3.log").write_text("")
    with pytest.raises(InputError, match=r"^--out: .*s3\.log exists"):
        seeds.main(SEEDS_ARGV + ["--out", str(tmp_path)])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s3.log"]  # nothing created


# ---------------------------------------------------------------- studies.bench
BENCH_TRIALS = 3
BENCH_ARGV = ["--quick", "--repeat", "1", "--trials", str(BENCH_TRIALS), "--no-interpreted",
              "--sections", "runs,sampled,requirements,tuning,search"]
TABLES = {  # section -> its columns
    "runs": ["formulation", "controller", "scenario", "jit", "build [s]", "median [ms]", "min [ms]", "max [ms]"],
    "sampled": ["what", "median [ms]", "min [ms]", "max [ms]"],
    "requirements": ["scenario", "what", "median [ms]", "min [ms]", "max [ms]", "ratio"],
    "tuning": ["storage", "trials", "wall [s]", "trials/s"],
    "search": ["search", "trials", "seed", "wall [s]", "trials/s", "trials/s, last 1", "best feasible"],
}


@pytest.fixture(scope="module")
def bench_run():
    """(tables by section, headline name -> printed value) of one small bench run."""
    rc, text = run_main(bench.main, BENCH_ARGV)
    assert rc == 0
    lines = text.splitlines()
    assert lines[0].startswith("JIT"), lines[0]
    heads = {i: sec for i, line in enumerate(lines) for sec, cols in TABLES.items()
             if line.split() == " ".join(cols).split()}
    assert sorted(heads.values()) == sorted(TABLES), f"tables found: {sorted(heads.values())}\n{text}"
    tables, seen = {}, 1
    for i, sec in heads.items():
        j = i + 1
        while j < len(lines) and lines[j].strip() and j not in heads:
            j += 1
        tables[sec] = read_table(lines[i:j], TABLES[sec])
        seen += j - i
    blank = max(i for i, line in enumerate(lines) if not line.strip())
    assert seen == blank, f"lines other than the named sections' tables before the headlines:\n{text}"
    headline = dict(line.split(": ", 1) for line in lines[blank + 1:])
    return tables, headline


def test_bench_sections_print_the_named_sections_and_their_headlines_only(bench_run):
    tables, headline = bench_run
    assert set(headline) == {"build_bsmc_s", "run_bsmc_s2_ms_reduced", "run_bsmc_s2_ms_ode", "sampled_1khz_10s_ms",
                             "requirements_cost_ratio_s2", "requirements_cost_ratio_s3",
                             "trials_per_s_default_storage",
                             *(f"search_{BENCH_TRIALS}_{tag}_{what}" for tag in ("default", "tpe_jobs1")
                               for what in ("trials_per_s", "trials_per_s_last_1", "best"))}
    runs = tables["runs"]
    assert sorted((r["formulation"], r["controller"], r["scenario"]) for r in runs) == sorted(
        (f, c, s) for f in ("reduced", "ode") for c in CONTROLLERS for s in ("1", "2"))
    assert [r["what"].split(":")[0] for r in tables["sampled"]] == ["scenario 3", "scenario 4"]
    assert [(r["scenario"], r["what"].split(" (")[0]) for r in tables["requirements"]] == [
        (s, w) for s in ("2", "3") for w in ("cost only", "tracked run", "Objective.evaluate")]
    assert [r["storage"] for r in tables["tuning"]] == ["journal file (default)", "in-memory", "sqlite"]
    for sec in ("runs", "sampled", "requirements"):  # a median lies within its min and max
        for r in tables[sec]:
            lo, med, hi = g4(r["min [ms]"]), g4(r["median [ms]"]), g4(r["max [ms]"])
            assert lo[0] <= med[1] and med[0] <= hi[1], f"{sec}: {r}"
    with pytest.raises(InputError, match=r"^--sections: unknown section 'tunning'"):
        bench.main(["--sections", "requirements,tunning"])


def test_bench_requirements_ratio_is_the_median_over_the_cost_only_median(bench_run):
    tables, headline = bench_run
    for s in ("2", "3"):
        cost_only, tracked, evaluate = [r for r in tables["requirements"] if r["scenario"] == s]
        assert cost_only["ratio"] == "1", cost_only
        for r in (tracked, evaluate):
            overlap(g4(r["ratio"]), ratio(g4(r["median [ms]"]), g4(cost_only["median [ms]"])),
                    f"scenario {s}, {r['what']}: ratio against median / cost-only median")
        line = fixed(headline[f"requirements_cost_ratio_s{s}"])
        overlap(line, g4(evaluate["ratio"]), f"requirements_cost_ratio_s{s} against the table's ratio")
        overlap(line, ratio(g4(evaluate["median [ms]"]), g4(cost_only["median [ms]"])),
                f"requirements_cost_ratio_s{s} against the table's medians")


def test_bench_trials_per_s_is_trials_over_wall(bench_run):
    tables, headline = bench_run
    for r in tables["tuning"]:
        assert int(r["trials"]) == BENCH_TRIALS, r
        overlap(g4(r["trials/s"]), ratio((BENCH_TRIALS, BENCH_TRIALS), g4(r["wall [s]"])), f"{r['storage']}")
    journal = tables["tuning"][0]
    line = fixed(headline["trials_per_s_default_storage"])
    overlap(line, g4(journal["trials/s"]), "trials_per_s_default_storage against the journal row")
    overlap(line, ratio((BENCH_TRIALS, BENCH_TRIALS), g4(journal["wall [s]"])),
            "trials_per_s_default_storage against trials / wall")


def test_bench_search_lines_are_its_table_cells(bench_run):
    """The default search against the earlier default's sampler and loop: each line is its row's cell, and the
    whole search's trials/s is trials over its wall time."""
    tables, headline = bench_run
    rows = tables["search"]
    assert [r["search"].split(" (")[0] for r in rows] == ["default", "tpe, --jobs 1"]
    for r, tag in zip(rows, ("default", "tpe_jobs1"), strict=True):
        assert int(r["trials"]) == BENCH_TRIALS, r
        overlap(g4(r["trials/s"]), ratio((BENCH_TRIALS, BENCH_TRIALS), g4(r["wall [s]"])), r["search"])
        for what, col, read in (("trials_per_s", "trials/s", fixed), ("trials_per_s_last_1", "trials/s, last 1", fixed),
                                ("best", "best feasible", g4)):
            overlap(read(headline[f"search_{BENCH_TRIALS}_{tag}_{what}"]), g4(r[col]), f"{tag} {what}")


def test_bench_run_and_sampled_headlines_are_their_table_cells(bench_run):
    tables, headline = bench_run

    def row(form, controller, scenario):
        (r,) = [r for r in tables["runs"] if (r["formulation"], r["controller"], r["scenario"], r["jit"])
                == (form, controller, scenario, "True")]
        return r

    overlap(fixed(headline["build_bsmc_s"]), g4(row("reduced", "bsmc", "1")["build [s]"]), "build_bsmc_s")
    overlap(fixed(headline["run_bsmc_s2_ms_reduced"]), g4(row("reduced", "bsmc", "2")["median [ms]"]),
            "run_bsmc_s2_ms_reduced")
    overlap(fixed(headline["run_bsmc_s2_ms_ode"]), g4(row("ode", "bsmc", "2")["median [ms]"]), "run_bsmc_s2_ms_ode")
    overlap(fixed(headline["sampled_1khz_10s_ms"]), g4(tables["sampled"][0]["median [ms]"]), "sampled_1khz_10s_ms")
