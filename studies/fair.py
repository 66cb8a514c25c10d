"""`python -m studies.fair`: every controller tuned by the same search under one torque limit.

Same sampler, budget, cost and scenarios for all, and one absolute peak-torque
limit (t = 0 included; default 30 N m, the real-drive limit of scenario 3).
Each controller's own baseline peak would give budgets that differ by orders
of magnitude, and "no worse than its own baseline" on convergence and RMS would
judge each law against defaults that command 120 to 6,400 N m: so the peak limit
is the only default requirement here (conv=off, rms=off); `--require` adds others.
Each controller is tuned once per seed (`--seeds`, default 1 2 3): a single tuning run
cannot carry a ranking, since the spread over seeds can be wider than the gaps between
controllers. Prints the controller table of every gain set, then per controller the
median and range of each metric over the seeds, and a ranking per metric that calls
an order significant only where the ranges do not overlap. The gains of each
controller's median seed (the seed whose objective is the median) are copied to
`<out>/median/` for `studies.compare`.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from controllers import CONTROLLERS
from model.errors import InputError
from tuning.cli import ArgumentParser, drive_overrides, parse_scenario, read_trajectory, run_cli
from tuning.paths import check_output_dir
from tuning.problem import Problem, add_problem_options, problem_from_args
from tuning.requirements import parse_requirement
from tuning.search import SearchConfig, run_search
from tuning.storage import check_storage, storage_default, storage_help
from tuning.tables import format_table

from .compare import controller_runs, mark_best, wide_summary, write_table

FAIR_STORAGE = "journal:runs/fair-journal.log"


def build_parser(problem_cls: type[Problem] = Problem) -> ArgumentParser:
    """The command's options; the Problem's fields come from tuning.problem (COMMANDS says which it sets itself)."""
    ap = ArgumentParser(prog="python -m studies.fair", description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", type=parse_scenario, default=[1, 2], metavar="N",
                    help="scenarios every controller is tuned and compared on")
    ap.add_argument("--trials", type=int, required=True, help="trials per controller")
    seeds = ap.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                       help="sampler seeds, one search per controller and seed (default: 1 2 3)")
    seeds.add_argument("--seed", type=int, default=None, help="a single seed (one search per controller)")
    ap.add_argument("--max-torque", type=float, default=30.0, help="one peak |tau_cmd| limit for all [N m]")
    ap.add_argument("--sampler", default="tpe", choices=("tpe", "nsga2"), help="a sampler that uses constraints")
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=list(CONTROLLERS),
                    help="controllers to tune")
    ap.add_argument("--storage", default=storage_default(FAIR_STORAGE), metavar="URL",
                    help=storage_help("Optuna storage", FAIR_STORAGE))
    ap.add_argument("--out", default="runs/fair", metavar="DIR", help="output folder (YAML, tables)")
    ap.add_argument("--require", action="append", default=[], metavar="REQ",
                    help="a further requirement for every controller, repeatable (e.g. 'rms<=1mrad', quoted)")
    add_problem_options(ap, problem_cls, command="studies.fair")  # the fields it sets itself: COMMANDS
    return ap


def main(argv: list[str] | None = None, problem_cls: type[Problem] = Problem) -> int:
    ap = build_parser(problem_cls)
    a = ap.parse_args(argv)
    run = {"trajectory": read_trajectory(a), "start": a.start, "disturbance": a.disturbance,
           "disturbance_scale": a.disturbance_scale}
    drive = drive_overrides(a)
    if a.trials < 1:
        raise InputError(f"--trials: expected at least 1, got {a.trials}")
    if not a.max_torque > 0:
        raise InputError(f"--max-torque: expected a positive torque in N m, got {a.max_torque}")
    check_storage(a.storage)
    check_output_dir(a.out, "--out")  # before any trial is added
    requirements = (parse_requirement("conv=off"), parse_requirement("rms=off"),
                    *(parse_requirement(r, "--require") for r in a.require))
    out = Path(a.out)
    scen = [str(s) for s in dict.fromkeys(a.scenarios)]
    seed_list = list(dict.fromkeys(a.seeds or ([a.seed] if a.seed is not None else [1, 2, 3])))

    def problem(controller: str, seed: int) -> Problem:
        return problem_from_args(a, problem_cls, fixed={
            "controller": controller, "scenarios": tuple(int(x) for x in scen), "max_torque": a.max_torque,
            "requirements": requirements, "disturbance_seed": seed, "robust_seed": seed})

    problem(next(iter(dict.fromkeys(a.controllers))), seed_list[0])  # bad input: before any trial
    exported, failed, values = [], [], {}  # values: controller -> [(objective, seed, path)]
    for c in dict.fromkeys(a.controllers):
        for seed in seed_list:
            name = f"fair-{c}-s{'-'.join(scen)}-{a.cost}-max{a.max_torque:g}-seed{seed}"
            path = out / f"{name}.yaml"
            cfg = SearchConfig(problem(c, seed), trials=a.trials, sampler=a.sampler, storage=a.storage, study=name,
                               export=str(path), summary=False, seed=seed)
            print(f"== {c}, seed {seed}", flush=True)
            res = run_search(cfg)  # its Ctrl-C handling ends with it: a Ctrl-C between searches raises here
            if res.interrupted:
                if res.best is not None:
                    exported.append(str(path))
                print(f"interrupted during {c}, seed {seed}: stopping; exported so far: "
                      f"{', '.join(exported) or 'none'}", file=sys.stderr)
                return 1
            if res.returncode == 0 and path.exists():
                exported.append(str(path))
                values.setdefault(c, []).append((sum(res.best.values), seed, path))
            else:
                failed.append(f"{c} (seed {seed})")
    medians = copy_median_seeds(values, out / "median")
    long, _ = controller_runs(list(dict.fromkeys(a.controllers)), [int(s) for s in scen], exported,
                              drive=drive, **run)
    long["breaks limit"] = long.groupby(["controller", "gains", "scenario"])["peak_tau"].transform("max") \
        > a.max_torque
    wide = wide_summary(long)
    breaks = long.groupby(["controller", "gains"], sort=False)["breaks limit"].any().reset_index()
    wide = wide.merge(breaks, on=["controller", "gains"])
    shown = mark_best(wide.drop(columns=["breaks limit"]))
    shown.insert(2, f"peak > {a.max_torque:g} N m", ["BREAKS" if b else "ok" for b in wide["breaks limit"]])
    print(f"\nfair comparison: one limit of {a.max_torque:g} N m on peak |tau_cmd| (t = 0 included), "
          f"{a.trials} {a.sampler} trials each, cost {a.cost} over scenarios {' '.join(scen)}, "
          f"seeds {' '.join(map(str, seed_list))}")
    print(format_table(shown))
    metrics = wide.drop(columns=["breaks limit"])
    spread = seed_spread(metrics)
    if len(seed_list) > 1 and len(spread):
        print(f"\ntuned gains over the {len(seed_list)} seeds: median (min-max)")
        print(format_table(spread))
        print()
        for line in rankings(metrics):
            print(line)
    out.mkdir(parents=True, exist_ok=True)
    files = write_table(long, out, "fair_long") + write_table(shown, out, "fair")
    if len(spread):
        files += write_table(spread, out, "fair_seeds")
    for f in files + medians:
        print(f"wrote {f}")
    if failed:
        print(f"no feasible gains found for: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def copy_median_seeds(values: dict, folder: Path) -> list[Path]:
    """Per controller, the gains of the seed whose objective is the median (the lower one of an even count),
    under their own name (it says the seed, and `studies.compare` labels the runs by it). An earlier run's
    median file of the same controller is removed, so that `<folder>/*.yaml` holds one file per controller."""
    paths = []
    for c, runs in values.items():
        runs = sorted(runs)
        _, _, path = runs[(len(runs) - 1) // 2]
        folder.mkdir(parents=True, exist_ok=True)
        mine = re.compile(rf"fair-{re.escape(c)}-s\d.*\.yaml")  # not fair-bsmc-lyap-s... for bsmc
        for old in folder.iterdir():
            if mine.fullmatch(old.name) and old.name != Path(path).name:
                old.unlink()
        dst = folder / Path(path).name
        shutil.copyfile(path, dst)
        paths.append(dst)
    return paths


def _spread(v: np.ndarray) -> tuple[float, float, float]:
    v = np.where(np.isnan(v), np.inf, v)  # never converged: the worst
    return float(np.median(v)), float(np.min(v)), float(np.max(v))


def seed_spread(wide: pd.DataFrame) -> pd.DataFrame:
    """Per controller, over its tuned gain sets: each numeric column as 'median (min-max)'."""
    tuned = wide[wide["gains"] != "default"]
    cols = [c for c in wide.columns[2:] if pd.api.types.is_numeric_dtype(wide[c])]

    def show(x: float) -> str:
        return "never" if np.isinf(x) else f"{x:.4g}"

    rows = []
    for c, g in tuned.groupby("controller", sort=False):
        row = {"controller": c, "seeds": len(g)}
        for col in cols:
            med, lo, hi = _spread(g[col].to_numpy(float))
            row[col] = f"{show(med)} ({show(lo)}-{show(hi)})"
        rows.append(row)
    return pd.DataFrame(rows)


def rankings(wide: pd.DataFrame) -> list[str]:
    """Per metric: the controllers by their median over the seeds; '<' where the ranges do not overlap
    (significant), '~' where they do."""
    tuned = wide[wide["gains"] != "default"]
    lines = []
    for col in [c for c in wide.columns[2:] if pd.api.types.is_numeric_dtype(wide[c])]:
        stats = sorted((*_spread(g[col].to_numpy(float)), c) for c, g in tuned.groupby("controller", sort=False))
        text = stats[0][3]
        for prev, cur in zip(stats, stats[1:], strict=False):
            text += (" < " if prev[2] < cur[1] else " ~ ") + cur[3]
        lines.append(f"ranking by {col}: {text}")
    return lines


if __name__ == "__main__":
    sys.exit(run_cli(main))


