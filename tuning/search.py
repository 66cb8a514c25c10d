"""`python -m tuning.search`: tune a controller's gains with Optuna and export them to YAML.

Every trial must meet the design requirements (tuning/requirements.py: by default no
worse than the default gains on convergence time, RMS error after 1 s and peak
command, per joint and scenario); the best feasible trial is exported, and the
command ends with a verdict table against the baseline. Re-running the same command
continues the same study. Ctrl-C (or SIGTERM) stops after the running trial; a
second Ctrl-C aborts it. Either way no trial is left RUNNING and the best gains so
far are exported.

The command is a thin layer over `tuning.tune` (tuning/job.py): it parses its flags
into a `Problem` (tuning/problem.py) and run options, installs the Ctrl-C handlers,
runs the job, prints and exports. `run_search(SearchConfig) -> SearchResult` is the
same job with the export, for the other commands that tune (`studies.fair`, `seeds`,
`bench`).
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import optuna
import pandas as pd

from model.errors import InputError, RunError

from .cli import DRIVE_OPTIONS, ArgumentParser, run_cli
from .job import (  # noqa: F401 (re-exported: the names the other commands and scripts use)
    RUN,
    SearchConfig,
    TuningResult,
    check_sampler,
    execute,
    refine_budget,
    replay_violates,
    run_flags,
    run_options,
    sampler_name,
    search_time_limit,
    tuner_rows,
)
from .objective import Objective
from .paths import check_output_file
from .problem import Problem, add_problem_options, problem_flags, problem_from_args
from .storage import PASSWORD_HINT, client_commands, has_password, storage_default, storage_help
from .study import GracefulStop, counts, named_constraints, pareto_front
from .tables import format_table
from .verdict import verdict_table, violations_text


@dataclass
class SearchResult:
    """What a search found and where its gains went. best: the best feasible trial (None: none meets the
    requirements; then `least_violating` is the closest one, exported under a name that says so)."""

    study: optuna.Study
    objective: Objective
    best: optuna.trial.FrozenTrial | None
    least_violating: optuna.trial.FrozenTrial | None
    export_path: Path | None
    verdict: list[dict] | None  # the verdict rows (SI units) of the exported trial, None without summary
    interrupted: bool
    aborted: bool
    wall: float  # s, the trials of this run
    n_run: int  # trials this run asked for
    config: SearchConfig | None = None
    refine_wall: float = 0.0  # s, --refine after the trials (building its model included)
    refine_budget: float | None = None  # s, what --refine was given
    tuning: TuningResult | None = None

    @property
    def feasible(self) -> bool:
        return self.best is not None

    @property
    def exported(self) -> optuna.trial.FrozenTrial | None:
        return self.best or self.least_violating

    @property
    def replay_disagrees(self) -> bool:
        """The tuner found the best feasible, but the 1 ms replay of the verdict finds a violation."""
        return self.best is not None and replay_violates(self.verdict)

    @property
    def returncode(self) -> int:
        """The command's exit code for this result: 0 tuned gains exported, 1 none or interrupted."""
        return 0 if (self.feasible and not self.replay_disagrees and not self.interrupted) else 1

    def table(self) -> pd.DataFrame | None:
        if self.verdict is None or self.exported is None:
            return None
        return verdict_table(self.verdict, f"trial {self.exported.number}")


def run_search(cfg: SearchConfig, log: Callable[[str], None] = print, restore_signals: bool = True,
               terms: Mapping[str, str] | None = None) -> SearchResult:
    """The command's job: `tune`'s (tuning.job.execute) with the Ctrl-C handlers installed, then the export of
    the best feasible gains (or the least violating under `<export>.infeasible.yaml`). The handlers are restored
    on return unless restore_signals is False (the CLI keeps them, so that a late Ctrl-C while the process ends
    changes nothing). terms: how errors and log lines name the fields (default: `flags()`, the command's)."""
    terms = flags(type(cfg.problem)) if terms is None else terms
    with said_in(terms):
        cfg.validate()
        name = cfg.study or cfg.problem.study_name()
        export_path = Path(cfg.export) if cfg.export else Path("runs") / f"{name}.yaml"
        check_output_file(export_path, "export")  # before any trial: a run must not end on an unwritable path
        check_output_file(infeasible_path(export_path), "export")
        with GracefulStop(restore=restore_signals) as stop:  # held to the end: a late Ctrl-C cannot cut the export
            res = execute(cfg, stop, log, terms=terms)
            path = None
            if res.exported is not None:
                # the replay decides too: gains the 1 ms replay finds violating never take the asked name
                target = export_path if res.feasible else infeasible_path(export_path)
                try:
                    path = res.save(target)
                except OSError as exc:  # a full disk: the write names no file, say which
                    raise OSError(exc.errno, exc.strerror, str(target)) from None
    return SearchResult(res.study, res.objective, res.best_trial, res.least_violating, path,
                        res.verdict_rows, res.interrupted, res.aborted, res.wall, res.n_run, cfg, res.refine_wall,
                        res.refine_budget, res)


def flags(problem_cls: type[Problem] = Problem) -> dict[str, str]:
    """How this command names each field: the run options' flags, the Problem's and the drive's."""
    return {**run_flags(), **{k: v[0] for k, v in problem_flags(problem_cls).items()},
            **{k: "--" + k.replace("_", "-") for k in DRIVE_OPTIONS}}


@contextlib.contextmanager
def said_in(terms: Mapping[str, str]):
    """Bad input raised inside is said in `terms` (a command: its flags)."""
    try:
        yield
    except (InputError, RunError) as exc:
        if not exc.names:
            raise
        raise exc.said_in(terms) from None


def infeasible_path(path: Path) -> Path:
    """runs/x.yaml -> runs/x.infeasible.yaml: gains that meet no requirement set never take the asked name."""
    return path.with_name(path.stem + ".infeasible" + (path.suffix or ".yaml"))


def add_run_options(ap: ArgumentParser, fields: tuple[str, ...] | None = None) -> None:
    """Register the run options (SearchConfig's fields with a flag), or just those in `fields`, with their
    defaults (tuning.job.RUN)."""
    groups: dict[str, object] = {}
    for f in run_options():
        if fields is not None and f.name not in fields:
            continue
        kw = dict(f.metadata["kwargs"])
        group = kw.pop("group", None)
        if group is None:
            g = ap
        elif (g := groups.get(group)) is None:
            g = groups[group] = ap.add_mutually_exclusive_group()
        if kw.get("action") != "store_false":
            kw.setdefault("default", f.default)
        if f.name == "storage":  # from $DELTA_STORAGE when the flag is not given, read as the parser is built
            kw["help"], kw["default"] = storage_help(kw["help"], f.default), storage_default(f.default)
        g.add_argument(f.metadata["flag"], dest=f.name, **kw)


def build_parser(problem_cls: type[Problem] = Problem) -> ArgumentParser:
    """The run options, then every field of `problem_cls` (tuning/problem.py) as its options."""
    ap = ArgumentParser(prog="python -m tuning.search", description=__doc__.splitlines()[0])
    add_run_options(ap)
    add_problem_options(ap, problem_cls, command="tuning.search")
    return ap


def config_from_args(a, problem_cls: type[Problem] = Problem, **run) -> SearchConfig:
    """The SearchConfig the parsed options describe (run: fields the caller sets itself)."""
    with said_in(flags(problem_cls)):
        check_sampler(sampler_name(a.sampler, a.multi_objective), a.multi_objective)  # the first thing it says
    p = problem_from_args(a, problem_cls)
    given = {f.name: getattr(a, f.name) for f in run_options() if hasattr(a, f.name)}
    return SearchConfig(p, **{**given, **run})


def report(res: SearchResult) -> None:
    """Counts, Pareto front, the verdict table and where the gains went."""
    obj, study = res.objective, res.study
    stopped = res.tuning.stopped_trials if res.tuning is not None else []
    if res.aborted:
        if stopped:
            nums = ", ".join(str(t.number) for t in stopped)
            print(f"aborted: trial{'s' if len(stopped) > 1 else ''} {nums} marked FAIL "
                  f"({stopped[0].user_attrs['fail_reason']})", file=sys.stderr)
        else:
            print("aborted: no trial was running, none was marked FAIL", file=sys.stderr)
    elif res.interrupted:
        print("stopped on request after the running trial", file=sys.stderr)
    c = counts(study)
    print(f"trials: {c['complete']} complete, {c['fail']} failed, {c['pruned']} pruned "
          f"({len(study.trials)} in the study; this run {res.wall:.1f} s"
          + (f", --refine {res.refine_wall:.1f} s of {res.refine_budget:.1f} s" if res.refine_budget is not None
             else "") + ")")
    planned = res.tuning.planned_total if res.tuning is not None else None
    if res.interrupted and planned is not None and len(study.trials) < planned:
        if res.config is not None and res.config.total is not None:
            print(f"the same command finishes the planned {planned} trials", file=sys.stderr)
        else:
            print(f"to finish the planned {planned} trials, run the same command with --total {planned} instead "
                  f"of --trials (a plain rerun runs {res.n_run} more)", file=sys.stderr)
    if res.exported is None:
        print("no complete trial yet: nothing exported")
        return
    if res.best is not None and len(obj.scenarios) > 1 and len(study.directions) > 1:
        print("Pareto front (feasible):")
        print(format_table(pd.DataFrame(
            [{"trial": t.number, **{f"value_s{s}": v for s, v in zip(obj.scenarios, t.values, strict=True)}}
             for t in pareto_front(study)])))
    table = res.table()
    if table is not None:
        ran = ", ".join(dict.fromkeys(obj.loop(obj.scenario(s)).settings.label for s in obj.scenarios))
        print(f"verdict: trial {res.exported.number} against the baseline (default gains), 1 ms replay, {ran}")
        print(format_table(table))
    if res.best is None:
        t = res.least_violating
        named = named_constraints(t)
        seen = [r for r in (res.verdict or []) if r["verdict"] == "violated"]
        if seen:
            what = "; ".join(f"{r['metric']}{_of_joint(r)} in scenario {r['scenario']}: "
                             f"{_value(r[f'trial {t.number}'])} > {r['bound']:.4g} {r['unit']}" for r in seen[:4])
        else:
            what = violations_text(named) + " (the tuner's own check, with its margin)"
        print(f"no trial meets the requirements. The least violating is trial {t.number}: {what}.")
        print(f"its gains: {res.export_path} (not exported as tuned gains)")
        return
    if res.replay_disagrees:
        bad = [f"{r['metric']}{_of_joint(r)} in scenario {r['scenario']}" for r in res.verdict
               if r["verdict"] == "violated"]
        print(f"the tuner's best (trial {res.best.number}) violates in the 1 ms replay: {'; '.join(bad)}; "
              f"its gains: {res.export_path} (not exported as tuned gains)")
        return
    if res.best.user_attrs.get("baseline"):
        print("note: no trial beat the default gains: the exported gains are the baseline itself")
    print(f"best feasible value {sum(res.best.values):.6g} (trial {res.best.number}); gains: {res.export_path}")
    url = res.config.storage
    print("open the study in Optuna's own clients: " + "; ".join(client_commands(url, study.study_name))
          + (" " + PASSWORD_HINT if has_password(url) else ""))


def _value(v: float) -> str:
    return "never" if isinstance(v, float) and math.isnan(v) else f"{v:.4g}"  # conv, settle: NaN is never


def _of_joint(row: dict) -> str:
    return "" if row["joint"] == "all" else f" of joint {row['joint']}"


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    # the command's own process: failures are counted and kept in user attributes, not logged; a bar without a
    # monitor thread (workers fork only while no other thread runs); CMA-ES's note on constraints said once here
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    from tqdm import tqdm

    tqdm.monitor_interval = 0
    warnings.filterwarnings("ignore", message="Constraints have been set, but CmaEsSampler")
    res = run_search(config_from_args(a), restore_signals=False)
    report(res)
    return res.returncode


if __name__ == "__main__":
    rc = run_cli(main)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C while the interpreter shuts down changes nothing
    sys.exit(rc)
