"""The verdict table: each requirement and metric of a gain set against the baseline, per scenario and joint.

Both are replayed as `studies.simulate --formulation <the study's> --dt 1e-3` replays
them; the bounds are the requirements' own (no tuner margin), so the table says what
an independent replay says.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from controllers import Gains
from model.motion import PickCycle

from .objective import Objective
from .requirements import METRICS, MOTION, BaselineMetrics, bounds, verdict

# metric -> (column in SimResult.metrics(), shown unit, factor from SI)
SHOWN = {"conv": ("convergence_time", "s", 1.0), "rms": ("rms_err_after_1s", "mrad", 1e3),
         "peak": ("peak_tau", "N m", 1.0), "chatter": ("chattering", "N m/s", 1.0),
         "settle": ("settle", "s", 1.0), "overshoot": ("overshoot", "mm", 1e3), "cart_peak": ("cart_peak", "mm", 1e3)}


def verdict_rows(obj: Objective, gains: Gains, label: str = "best") -> list[dict]:
    """One row per (scenario, metric, joint), plus the cost per scenario. Values in SI units."""
    rows = []
    base_runs, runs = obj.replay(obj.default_gains), obj.replay(gains)
    for s in obj.scenarios:
        cb, cg = base_runs[s].cost(obj.cost), runs[s].cost(obj.cost)
        rows.append({"scenario": s, "metric": obj.cost, "joint": "all", "unit": METRIC_UNIT[obj.cost],
                     "baseline": cb, label: cg, "bound": math.nan, "verdict": verdict(obj.cost, cg, cb, math.inf)})
        rows += metric_rows(runs[s].metrics(), base_runs[s].metrics(), s, list(obj.requirements),
                            obj.scenario(s).drive.tau_max, obj.max_torque, label)
        rows += motion_rows(runs[s], base_runs[s], s, list(obj.requirements), label)
    return rows


def motion_rows(run, base, scenario: int, reqs: list, label: str = "best") -> list[dict]:
    """The motion metrics of one scenario (the worst cycle's): all three on a pick cycle, else those required."""
    bnd = bounds(BaselineMetrics((0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)), scenario, reqs, None, None)
    mg, mb = run.motion().worst(), base.motion().worst()
    pick = isinstance(run.meta.get("trajectory"), PickCycle)
    if pick and not len(run.motion().place):
        return []  # no complete cycle: nothing to read (a tuning Problem refuses a motion requirement then)
    rows = []
    for metric in MOTION:
        lim = float(bnd[metric][0])
        if not (pick or math.isfinite(lim)):
            continue
        rows.append({"scenario": scenario, "metric": metric, "joint": "all", "unit": METRICS[metric][1],
                     "baseline": mb[metric], label: mg[metric], "bound": lim,
                     "verdict": verdict(metric, mg[metric], mb[metric], lim)})
    return rows


def metric_rows(mg: pd.DataFrame, mb: pd.DataFrame, scenario: int, reqs: list, tau_max: float | None,
                max_torque: float | None, label: str = "best") -> list[dict]:
    """The requirement rows of one scenario from two SimResult.metrics() tables (gains, baseline)."""
    bnd = bounds(BaselineMetrics.from_metrics(mb), scenario, reqs, tau_max, max_torque)
    rows = []
    for metric in METRICS:
        if metric in MOTION:
            continue
        col = SHOWN[metric][0]
        for j in range(3):
            b, v, lim = float(mb[col].iloc[j]), float(mg[col].iloc[j]), float(bnd[metric][j])
            if metric == "chatter" and not math.isfinite(lim):
                continue  # reported only when required
            rows.append({"scenario": scenario, "metric": metric, "joint": j + 1, "unit": METRICS[metric][1],
                         "baseline": b, label: v, "bound": lim, "verdict": verdict(metric, v, b, lim)})
    return rows


METRIC_UNIT = {"ise": "rad^2 s", "iae": "rad s", "itae": "rad s^2"}


def verdict_table(rows: list[dict], label: str = "best") -> pd.DataFrame:
    """For printing: units in the headers, rms in mrad, 'never' and 'none' spelled out."""
    out = []
    for r in rows:
        m = r["metric"]
        unit, f = (SHOWN[m][1], SHOWN[m][2]) if m in SHOWN else (r["unit"], 1.0)

        def show(v, m=m, f=f):
            if m in ("conv", "settle") and isinstance(v, float) and math.isnan(v):
                return "never"
            return f"{v * f:.4g}"

        bound = r["bound"]
        out.append({"scenario": r["scenario"], "metric [unit]": f"{m} [{unit}]", "joint": r["joint"],
                    "baseline": show(r["baseline"]), label: show(r[label]),
                    "requirement": ("objective" if m not in SHOWN else "none" if not np.isfinite(bound)
                                    else f"<= {bound * f:.4g}"),
                    "verdict": r["verdict"]})
    return pd.DataFrame(out)


def plain(rows: list[dict], label: str = "best") -> list[dict]:
    """The rows as the YAML records them: SI units, None for 'never' and 'none'."""
    def num(v):
        return None if isinstance(v, float) and not math.isfinite(v) else float(v)

    return [{"scenario": int(r["scenario"]), "metric": r["metric"], "joint": r["joint"], "unit": r["unit"],
             "value": num(r[label]), "baseline": num(r["baseline"]), "bound": num(r["bound"]),
             "verdict": r["verdict"]} for r in rows]


def violations_text(named: dict[str, float], n: int = 3) -> str:
    """The worst violations of a trial's constraints (`s2_rms_1`: relative), as a sentence."""
    worst = sorted(((v, k) for k, v in named.items() if v > 0), reverse=True)[:n]
    parts = []
    for v, key in worst:
        s, rest = key.split("_", 1)
        metric, _, j = rest.rpartition("_") if rest[-1].isdigit() else (rest, "", "")
        who = f" of joint {j}" if j else ""
        parts.append(f"{METRICS[metric][0]}{who} in scenario {s.removeprefix('s')} exceeds its bound "
                     f"by {100 * v:.3g} %")
    return "; ".join(parts) if parts else "none"
