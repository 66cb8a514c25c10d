"""`python -m studies.compare`: controllers and tuning studies side by side.

Controller table: every (controller, gain set, scenario) simulated as
`studies.simulate` does, one long-form row per run and joint, and a wide
summary with the best value of each column marked. Study table: one row per
Optuna study. Files go under --out: CSV and Markdown of both tables, and PNGs.
"""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import optuna
import pandas as pd

from controllers import CONTROLLERS
from model.errors import InputError
from model.params import DeltaParams, write_text_atomic
from model.scenarios import get_scenario
from model.trajectories import DEFAULT_TRAJECTORY
from tuning.cli import (
    REQUIREMENTS_GROUP,
    ArgumentParser,
    add_requirement_options,
    add_run_options,
    drive_overrides,
    parse_requirements,
    parse_scenario,
    replay_path,
    run_cli,
)
from tuning.gains_io import load_gains, recorded_start, recorded_trajectory
from tuning.paths import check_output_dir
from tuning.storage import DEFAULT_STORAGE, display_url, open_storage, storage_default, storage_help, study_names
from tuning.study import best_trial, feasible, pareto_front
from tuning.study_table import study_table
from tuning.tables import format_table, to_markdown
from tuning.verdict import metric_rows

from .plots import overlay_errors, plt, save
from .simulate import simulate

# (column, aggregate over joints, smaller is better)
SUMMARY = [("ise", "sum"), ("convergence_time", "per-joint"), ("rms_err_after_1s", "max"), ("peak_tau", "max"),
           ("chattering", "mean")]


def gain_sets(controllers: list[str], gains_paths: list[str]) -> list[tuple[str, str, object]]:
    """(controller, label, Gains or None for the defaults)."""
    sets: list[tuple[str, str, object]] = [(c, "default", None) for c in controllers]
    for path in gains_paths:
        gf = load_gains(path)
        if gf.controller not in controllers:
            raise InputError(f"--gains: {path} holds gains for {gf.controller!r}, which is not in --controllers "
                             f"({' '.join(controllers)})")
        sets.append((gf.controller, Path(path).stem, path))
    return sets


def recorded_path(gains_paths: list[str]) -> tuple:
    """The gains file whose recorded path and start a comparison runs on where no flag says (they must agree),
    as (GainsFile or None, its path)."""
    files = [(load_gains(p), p) for p in gains_paths]
    seen = {}
    for gf, p in files:
        seen.setdefault((str(recorded_trajectory(gf, p) or DEFAULT_TRAJECTORY), recorded_start(gf, p) or "home"),
                        p)
    if len(seen) > 1:
        (k1, p1), (k2, p2) = list(seen.items())[:2]
        raise InputError(f"--gains: {p1} was tuned on {k1[0]} from {k1[1]}, {p2} on {k2[0]} from {k2[1]}; give "
                         "--trajectory and --start to compare them on one path")
    return files[0] if files else (None, "")


def controller_runs(controllers, scenarios, gains_paths, **run_options):
    rows, runs = [], {}
    for c, label, path in gain_sets(controllers, gains_paths):
        for s in scenarios:
            res = simulate(c, s, gains_path=path, **run_options)
            m = res.metrics()
            m.insert(1, "gains", label)
            rows.append(m)
            runs[c, label, s] = res
    return pd.concat(rows, ignore_index=True), runs


def wide_summary(long: pd.DataFrame) -> pd.DataFrame:
    """Rows: controller and gain set; columns: key metrics per scenario; best marked with '*'."""
    out = []
    for (c, g), grp in long.groupby(["controller", "gains"], sort=False):
        row = {"controller": c, "gains": g}
        for s, sg in grp.groupby("scenario"):
            sg = sg.sort_values("joint")
            row[f"s{s} ise"] = float(sg["ise"].sum())
            for j, v in enumerate(sg["convergence_time"]):
                row[f"s{s} conv{j + 1} [s]"] = float(v)
            row[f"s{s} rms [mrad]"] = 1e3 * float(sg["rms_err_after_1s"].max())
            row[f"s{s} peak [N m]"] = float(sg["peak_tau"].max())
            row[f"s{s} chatter [N m/s]"] = float(sg["chattering"].mean())
            row[f"s{s} chatter cmd [N m/s]"] = float(sg["chattering_cmd"].mean())
        out.append(row)
    return pd.DataFrame(out)


def requirement_column(long: pd.DataFrame, reqs: list) -> list[str]:
    """Per gain set, in wide_summary's row order: 'baseline', 'met', or the violated requirements
    (against the same controller's default gains; defaults: no worse than them, as tuning.search)."""
    out = []
    for (c, g), grp in long.groupby(["controller", "gains"], sort=False):
        if g == "default":
            out.append("baseline")
            continue
        bad = []
        for s, sg in grp.groupby("scenario"):
            base = long[(long.controller == c) & (long.gains == "default") & (long.scenario == s)].sort_values("joint")
            tau_max = get_scenario(int(s)).drive.tau_max
            rows = metric_rows(sg.sort_values("joint"), base, int(s), reqs, tau_max, None)
            bad += [f"s{s}:{r['metric']}_{r['joint']}" for r in rows if r["verdict"] == "violated"]
        out.append("met" if not bad else "violated: " + ", ".join(bad))
    return out


def mark_best(wide: pd.DataFrame) -> pd.DataFrame:
    """Strings, with '*' after the smallest value of each numeric column (NaN never best)."""
    shown = wide.copy().astype(object)
    for col in [c for c in wide.columns[2:] if pd.api.types.is_numeric_dtype(wide[c])]:
        vals = pd.to_numeric(wide[col], errors="coerce")
        best = np.nanmin(vals.to_numpy()) if vals.notna().any() else math.nan
        shown[col] = [("never" if math.isnan(v) else f"{v:.4g}" + (" *" if v == best else "")) for v in vals]
    return shown


def load_studies(storage_url: str, names: list[str] | None, all_studies: bool) -> list[optuna.Study]:
    storage = open_storage(storage_url, create=False)  # a reading command creates no storage
    have = study_names(storage)
    if not have:
        raise InputError(f"--storage: {display_url(storage_url)} holds no study")
    wanted = have if all_studies else names or []
    missing = [n for n in wanted if n not in have]
    if missing:
        raise InputError(f"--studies: no study {missing[0]!r} in {display_url(storage_url)} "
                         f"(it holds: {', '.join(have)})")
    return [optuna.load_study(study_name=n, storage=storage) for n in wanted]


def plot_histories(studies, path) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for st in studies:
        trials = sorted(st.get_trials(deepcopy=False), key=lambda t: t.number)
        best, xs, ys = math.inf, [], []
        for t in trials:
            if t.state == optuna.trial.TrialState.COMPLETE and feasible(t):
                best = min(best, sum(t.values))
            if math.isfinite(best):
                xs.append(t.number)
                ys.append(best)
        ax.step(xs, ys, where="post", label=st.study_name)
    ax.set(xlabel="trial", ylabel="best feasible objective so far", yscale="log", title="optimisation histories")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save(fig, path)


def plot_importances(study, path) -> Path | None:
    done = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if len(done) < 4:
        return None
    evaluator = optuna.importance.PedAnovaImportanceEvaluator()  # needs no extra dependency
    with warnings.catch_warnings():  # it warns that low targets are good: they are
        warnings.simplefilter("ignore", UserWarning)
        imp = optuna.importance.get_param_importances(study, evaluator=evaluator, target=lambda t: sum(t.values))
    fig, ax = plt.subplots(figsize=(7, 0.3 * len(imp) + 1.5))
    names = list(imp)[::-1]
    ax.barh(names, [imp[n] for n in names])
    ax.set(xlabel="importance (PED-ANOVA)", title=f"parameter importances: {study.study_name}")
    fig.tight_layout()
    return save(fig, path)


def plot_pareto(study, path) -> Path | None:
    if len(study.directions) < 2:
        return None
    done = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    front = pareto_front(study)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter([t.values[0] for t in done], [t.values[1] for t in done], s=8, c="0.7", label="trials")
    ax.plot([t.values[0] for t in front], [t.values[1] for t in front], "o-", c="C3", label="Pareto front (feasible)")
    sc = study.user_attrs.get("config", {}).get("scenarios", [1, 2])
    ax.set(xlabel=f"objective, scenario {sc[0]}", ylabel=f"objective, scenario {sc[1]}", xscale="log", yscale="log",
           title=study.study_name)
    ax.legend()
    return save(fig, path)


def write_table(df: pd.DataFrame, out: Path, name: str) -> list[Path]:
    write_text_atomic(out / f"{name}.csv", df.to_csv(index=False))
    write_text_atomic(out / f"{name}.md", to_markdown(df))
    return [out / f"{name}.csv", out / f"{name}.md"]


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.compare", description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=list(CONTROLLERS),
                    help="controllers whose default gains are compared")
    ap.add_argument("--scenarios", nargs="+", type=parse_scenario, default=[1, 2], metavar="N",
                    help="scenarios to simulate")
    ap.add_argument("--gains", nargs="*", default=[], help="exported gains YAML files to compare too")
    ap.add_argument("--storage", default=storage_default(DEFAULT_STORAGE), metavar="URL",
                    help=storage_help("Optuna storage holding the studies", DEFAULT_STORAGE))
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--studies", nargs="+", default=None, help="studies to tabulate")
    g.add_argument("--all-studies", action="store_true", help="every study in the storage")
    ap.add_argument("--out", default="runs/compare", help="output folder")
    ap.add_argument("--duration", type=float, default=10.0, help="horizon [s]")
    add_requirement_options(ap.add_argument_group(REQUIREMENTS_GROUP))
    add_run_options(ap)
    ap.add_argument("--params", default=None, metavar="FILE.yaml",
                    help="the plant, also the laws' model (a DeltaParams YAML with its joint friction; default: the "
                         "paper's robot)")
    a = ap.parse_args(argv)
    reqs = parse_requirements(a.require, a.requirements)
    # the files must agree on the path only where no flag gives it; the first file's scale otherwise
    first = (load_gains(a.gains[0]), a.gains[0]) if a.gains else (None, "")
    replay_path(a, *(recorded_path(a.gains) if a.trajectory is None or a.start is None else first))
    run_options = {"trajectory": a.trajectory, "start": a.start, "disturbance": a.disturbance, "seed": a.seed,
                   "disturbance_scale": a.disturbance_scale, "drive": drive_overrides(a),
                   "params": DeltaParams.from_yaml(a.params) if a.params else None}
    controllers = list(dict.fromkeys(a.controllers))
    scenarios = list(dict.fromkeys(a.scenarios))
    gain_sets(controllers, a.gains)  # validate before any work
    check_output_dir(a.out, "--out")
    studies = load_studies(a.storage, a.studies, a.all_studies) if (a.studies or a.all_studies) else []
    out = Path(a.out)

    long, runs = controller_runs(controllers, scenarios, a.gains, duration=a.duration, **run_options)
    wide = wide_summary(long)
    wide["requirements"] = requirement_column(long, list(reqs))
    print("controller table (* marks the best of each column; lower is better)")
    print(format_table(mark_best(wide)))
    out.mkdir(parents=True, exist_ok=True)
    files = write_table(long, out, "controllers_long") + write_table(mark_best(wide), out, "controllers")
    for s in scenarios:
        sel = [(f"{c} ({g})", r) for (c, g, ss), r in runs.items() if ss == s]
        files.append(overlay_errors(sel, out / f"errors_s{s}.png", title=f"joint errors, scenario {s}"))
    if studies:
        table = study_table(studies)
        print("\nstudy table")
        print(format_table(table.drop(columns=["best gains"]), nan="-"))
        for _, r in table.iterrows():
            print(f"  {r['study']}: best gains {r['best gains']}")
        files += write_table(table, out, "studies")
        files.append(plot_histories(studies, out / "histories.png"))
        for st in studies:
            for f in (plot_importances(st, out / f"importance_{st.study_name}.png"),
                      plot_pareto(st, out / f"pareto_{st.study_name}.png")):
                if f is not None:
                    files.append(f)
            if best_trial(st, len(st.directions) > 1) is None:
                print(f"  {st.study_name}: no feasible trial", file=sys.stderr)
    for f in files:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
