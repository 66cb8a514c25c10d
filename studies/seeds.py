"""`python -m studies.seeds`: the main job over several seeds, each in its own fresh storage.

A single tuning run cannot carry a claim about the tuner: this runs `tuning.search`
(through `run_search`) once per seed, in a fresh journal file under a temporary folder,
and prints one row per seed (whether the exported gains meet every requirement in the
1 ms replay of the verdict, their cost against the baseline's, the worst joint's
convergence time and RMS after 1 s), then the median and range over the seeds.
`--out DIR` keeps each seed's journal and gains (`DIR/s<seed>.log`, `DIR/s<seed>.yaml`).
"""

from __future__ import annotations

import contextlib
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from model.errors import InputError
from tuning.cli import ArgumentParser, run_cli
from tuning.job import RUN, sampler_name
from tuning.paths import check_output_dir, check_output_file
from tuning.problem import Problem, add_problem_options, problem_from_args
from tuning.search import SearchConfig, run_search
from tuning.study import SAMPLERS
from tuning.tables import format_table


def parse_seeds(text: str) -> list[int]:
    """'1-10' or '1,2,5' or '3'."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--seeds: expected a range like 1-10 or a list like 1,2,5, got {text!r}") from None
    if not seeds:
        raise InputError(f"--seeds: {text!r} names no seed")
    return seeds


def seed_row(seed: int, res) -> dict:
    rows = res.verdict or []
    label = f"trial {res.exported.number}" if res.exported is not None else None
    cost = [r for r in rows if r["joint"] == "all"]
    conv = [r for r in rows if r["metric"] == "conv"]
    rms = [r for r in rows if r["metric"] == "rms"]

    def worst(rs, key):
        v = np.array([r[key] for r in rs], float)
        return float(np.inf if np.isnan(v).any() else v.max()) if len(v) else np.nan

    ise = cost
    if res.objective.cost != "ise" and res.exported is not None:  # the paper's cost too, from one more replay
        from tuning.space import params_to_gains

        gains = params_to_gains(res.objective.controller, res.exported.params)
        ise = [{label: r.cost("ise"), "baseline": b.cost("ise")} for r, b in
               zip(res.objective.replay(gains).values(), res.objective.replay(res.objective.default_gains).values(),
                   strict=True)]
    return {
        "seed": seed,
        "ise [rad^2 s]": sum(r[label] for r in ise) if label else np.nan,
        "meets every requirement": "yes" if res.feasible and not any(r["verdict"] == "violated" for r in rows)
        else "no",
        "cost": sum(r[label] for r in cost) if label else np.nan,
        "baseline cost": sum(r["baseline"] for r in cost),
        "worst conv [s]": worst(conv, label) if label else np.nan,
        "baseline worst conv [s]": worst(conv, "baseline"),
        "worst rms [mrad]": 1e3 * worst(rms, label) if label else np.nan,
        "baseline worst rms [mrad]": 1e3 * worst(rms, "baseline"),
        "trial": res.exported.number if res.exported is not None else -1,
        "trials [s]": res.wall,
    }


def build_parser(problem_cls: type[Problem] = Problem) -> ArgumentParser:
    """The command's options; the Problem's fields come from tuning.problem (COMMANDS says which it sets itself)."""
    ap = ArgumentParser(prog="python -m studies.seeds", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=parse_seeds, default=parse_seeds("1-10"), metavar="RANGE",
                    help="seeds, e.g. 1-10 or 1,3,7 (default: 1-10)")
    ap.add_argument("--trials", type=int, default=RUN.trials, metavar="N", help="trials per seed")
    ap.add_argument("--sampler", default=RUN.sampler, choices=SAMPLERS,
                    help="the search's sampler (default: the search's own, joints)")
    ap.add_argument("--jobs", type=int, default=RUN.jobs, metavar="K",
                    help="trials drawn and evaluated at once (the search's --jobs)")
    ap.add_argument("--reference", type=float, default=None, metavar="ISE",
                    help="an ISE in rad^2 s (e.g. the best known) to read each seed's ISE against: adds its ratio "
                         "and the count within 1.15 times it")
    ap.add_argument("--csv", default=None, metavar="PATH", help="also write the per-seed table here")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="keep each seed's journal and exported gains here, s<seed>.log and s<seed>.yaml "
                         "(s<seed>.infeasible.yaml when it meets no requirement set); default: a temporary "
                         "folder, removed at the end")
    add_problem_options(ap, problem_cls, command="studies.seeds")  # the fields it sets itself: COMMANDS
    return ap


def main(argv: list[str] | None = None, problem_cls: type[Problem] = Problem) -> int:
    ap = build_parser(problem_cls)
    a = ap.parse_args(argv)
    if a.trials < 1:
        raise InputError(f"--trials: expected at least 1, got {a.trials}")
    if a.jobs < 1:
        raise InputError(f"--jobs: expected at least 1, got {a.jobs}")
    if a.reference is not None and not (np.isfinite(a.reference) and a.reference > 0):
        raise InputError(f"--reference: expected an ISE > 0 in rad^2 s, got {a.reference}")

    def problem(seed: int) -> Problem:
        return problem_from_args(a, problem_cls, fixed={"disturbance_seed": seed, "robust_seed": seed})

    problem(a.seeds[0])  # bad input: before any run
    check_output_file(a.csv, "--csv")
    check_output_dir(a.out, "--out")
    if a.out:  # each seed needs a fresh storage: a journal left there would be continued, not restarted
        for seed in a.seeds:
            for name in (f"s{seed}.log", f"s{seed}.yaml", f"s{seed}.infeasible.yaml"):
                if (Path(a.out) / name).exists():
                    raise InputError(f"--out: {Path(a.out) / name} exists; give a folder without seed {seed}'s "
                                     "files (each seed runs in a fresh storage)")
    rows = []
    with (contextlib.nullcontext(a.out) if a.out else tempfile.TemporaryDirectory(prefix="delta-seeds-")) as tmp:
        for seed in a.seeds:
            cfg = SearchConfig(problem(seed), trials=a.trials, seed=seed, sampler=a.sampler, jobs=a.jobs,
                               storage=f"journal:{Path(tmp) / f's{seed}.log'}",
                               export=str(Path(tmp) / f"s{seed}.yaml"), progress=False)
            print(f"seed {seed} ...", file=sys.stderr, flush=True)
            rows.append(seed_row(seed, run_search(cfg, log=lambda _: None)))
    df = pd.DataFrame(rows)
    if a.reference is not None:
        df.insert(2, "ise / reference", df["ise [rad^2 s]"] / a.reference)
    sampler = a.sampler or sampler_name(None, a.multi_objective)
    print(f"{a.controller}, scenarios {' '.join(map(str, a.scenarios))}, {a.trials} trials per seed with {sampler}"
          f"{f', {a.jobs} at a time' if a.jobs > 1 else ''}, "
          f"cost {a.cost}; each seed in a fresh storage; verdicts from a 1 ms replay")
    print(format_table(df))
    ok = df["meets every requirement"] == "yes"
    cost, base = df["cost"].to_numpy(float), df["baseline cost"].to_numpy(float)
    print(f"meets every requirement: {int(ok.sum())} of {len(df)}; cost median {np.nanmedian(cost):.4g} "
          f"(range {np.nanmin(cost):.4g}-{np.nanmax(cost):.4g}) against the baseline's {base[0]:.4g}: "
          f"{base[0] / np.nanmedian(cost):.2f}x lower at the median ({np.nanmin(base / cost):.2f}x-"
          f"{np.nanmax(base / cost):.2f}x)")
    print(f"medians over the seeds: ise {df['ise [rad^2 s]'].median():.4g} rad^2 s, worst joint's convergence "
          f"{df['worst conv [s]'].median():.4g} s, worst joint's rms after 1 s "
          f"{df['worst rms [mrad]'].median():.4g} mrad")
    if a.reference is not None:
        r = df["ise / reference"].to_numpy(float)
        print(f"ise against the reference {a.reference:.6g} rad^2 s: median {np.nanmedian(r):.3f}x, worst "
              f"{np.nanmax(r):.3f}x; within 1.15x: {int((r <= 1.15).sum())} of {len(r)}")
    print(f"trials' wall time per seed: median {df['trials [s]'].median():.2f} s "
          f"({df['trials [s]'].min():.2f}-{df['trials [s]'].max():.2f})")
    if a.csv:
        from model.params import write_text_atomic

        write_text_atomic(Path(a.csv), df.to_csv(index=False))
    return 0 if ok.all() else 1


if __name__ == "__main__":
    sys.exit(run_cli(main))
