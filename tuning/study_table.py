"""One row per Optuna study: what it tuned, how far it got, and how fast."""

from __future__ import annotations

import math
from typing import Any

import optuna
import pandas as pd
from optuna.trial import TrialState

from .study import best_trial, counts, feasible, trial_seconds

WITHIN = 0.01  # "within 1 % of the best"


def study_row(study: optuna.Study) -> dict[str, Any]:
    cfg = study.user_attrs.get("config", {})
    multi = bool(cfg.get("multi_objective", len(study.directions) > 1))
    trials = study.get_trials(deepcopy=False)
    c = counts(study)
    best = best_trial(study, multi)
    row: dict[str, Any] = {
        "study": study.study_name,
        "controller": cfg.get("controller", "?"),
        "scenarios": " ".join(map(str, cfg.get("scenarios", []))),
        "cost": cfg.get("cost", "?"),
        "sampler": study.user_attrs.get("sampler", "?"),
        "complete": c["complete"], "failed": c["fail"], "pruned": c["pruned"],
        "best": math.nan, "best trial": -1, "trials to 1%": -1, "trial time to 1% [s]": math.nan,
        "baseline": math.nan, "improvement [%]": math.nan, "best gains": "",
    }
    if best is None:
        return row
    best_value = sum(best.values)
    row.update({"best": best_value, "best trial": best.number})
    row["best gains"] = ", ".join(f"{k}={v:.4g}" for k, v in sorted(best.params.items()))
    running, busy = math.inf, 0.0  # busy: the trials' own durations, not the idle time between two runs
    for t in sorted(trials, key=lambda t: t.number):
        busy += trial_seconds(t)
        if t.state == TrialState.COMPLETE and feasible(t):
            running = min(running, sum(t.values))
        if running <= best_value + WITHIN * abs(best_value):
            row["trials to 1%"] = t.number + 1
            row["trial time to 1% [s]"] = busy
            break
    base = next((t for t in trials if t.user_attrs.get("baseline")), None)
    if base is not None and base.state == TrialState.COMPLETE:
        bv = sum(base.values)
        row["baseline"] = bv
        row["improvement [%]"] = 100.0 * (bv - best_value) / bv if bv else math.nan
    return row


def study_table(studies: list[optuna.Study]) -> pd.DataFrame:
    return pd.DataFrame([study_row(s) for s in studies])
