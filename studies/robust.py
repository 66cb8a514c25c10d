"""`python -m studies.robust`: a controller over random draws of payload, disturbance phase and noise.

One ClosedLoop serves every sample: the draws change parameters and inputs, nothing
is rebuilt. Prints metric quantiles (5/50/95 %) per joint; writes a CSV of every
sample and a histogram PNG.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from controllers.closed_loop import shared_loop
from controllers.results import SHOWN_METRICS
from model.errors import InputError
from model.params import DeltaParams, write_text_atomic
from model.scenarios import get_scenario
from model.trajectories import DEFAULT_TRAJECTORY
from tuning.cli import (
    ArgumentParser,
    add_run_options,
    controller_arg,
    drive_overrides,
    parse_scenario,
    replay_path,
    run_cli,
)
from tuning.gains_io import load_gains
from tuning.paths import check_output_dir
from tuning.robust import draws
from tuning.tables import format_table

from .plots import plt, save

METRICS = ("ise", "rms_err_after_1s", "max_err_after_1s", "convergence_time", "peak_tau", "rms_tau_after_1s",
           "chattering", "saturated_fraction")


def robust_samples(controller: str, scenario: int, n: int, seed: int, gains_path: str | None = None,
                   duration: float = 10.0, trajectory: str = DEFAULT_TRAJECTORY, start: str = "home",
                   disturbance: str = "scenario", disturbance_scale: float = 1.0,
                   drive: dict | None = None, params: DeltaParams | None = None) -> pd.DataFrame:
    """Each draw replaces the payload, the paper disturbance's phase and the noise seed of the scenario."""
    gains = load_gains(gains_path, controller=controller).gains if gains_path else None
    base = get_scenario(scenario, disturbance, seed=seed, scale=disturbance_scale, **(drive or {}))
    loop = shared_loop(controller, base.settings.replace(trajectory=trajectory), params)
    rows = []
    for i, d in enumerate(tqdm(draws(n, seed), file=sys.stderr, unit="sample", mininterval=0.5)):
        res = loop.run(gains, d.apply(base), start=start, duration=duration, dt=1e-3)
        m = res.metrics()
        m.insert(0, "sample", i)
        m["m_load"], m["noise_seed"] = d.m_load, d.noise_seed
        for j in range(3):
            m[f"phase{j + 1}"] = d.phase[j]
        rows.append(m)
    return pd.concat(rows, ignore_index=True)


def quantiles(samples: pd.DataFrame) -> pd.DataFrame:
    """5/50/95 % per metric and joint; a joint that never converged counts as +inf ("never")."""
    rows = []
    for metric in METRICS:
        for j, g in samples.groupby("joint"):
            v = g[metric].to_numpy(float)
            if metric == "convergence_time":
                v = np.where(np.isnan(v), np.inf, v)
            q = np.quantile(v, [0.05, 0.5, 0.95], method="inverted_cdf")
            rows.append({"metric": metric, "joint": j, "q05": q[0], "q50": q[1], "q95": q[2]})
    out = pd.DataFrame(rows)
    return out.replace(np.inf, np.nan)


def shown_quantiles(q: pd.DataFrame) -> pd.DataFrame:
    """For printing: the metric with its unit, errors in mrad (the CSV keeps SI units)."""
    out = q.copy()
    for i, m in enumerate(out["metric"]):
        head, f = SHOWN_METRICS[m]
        out.loc[i, "metric"] = head
        for c in ("q05", "q50", "q95"):
            out.loc[i, c] = out.loc[i, c] * f
    return out


def histogram(samples: pd.DataFrame, path, title: str) -> Path:
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    per = samples.groupby("sample").agg(ise=("ise", "sum"), rms=("rms_err_after_1s", "max"),
                                        peak=("peak_tau", "max"), m_load=("m_load", "first"))
    axes[0].hist(per["ise"], bins=20)
    axes[0].set(xlabel="ISE, sum over joints [rad^2 s]", ylabel="samples")
    axes[1].hist(1e3 * per["rms"], bins=20)
    axes[1].set(xlabel="RMS error after 1 s, worst joint [mrad]")
    axes[2].scatter(per["m_load"], 1e3 * per["rms"], s=10)
    axes[2].set(xlabel="payload m_load [kg]", ylabel="RMS error after 1 s [mrad]")
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.robust", description=__doc__.splitlines()[0])
    controller_arg(ap)
    ap.add_argument("--gains", help="gains YAML")
    ap.add_argument("--scenario", type=parse_scenario, default=4, metavar="N", help="scenario the draws vary")
    ap.add_argument("--samples", type=int, default=100, metavar="K", help="random draws")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws (and of a random disturbance)")
    ap.add_argument("--duration", type=float, default=10.0, metavar="S", help="horizon [s]")
    ap.add_argument("--out", default="runs/robust", help="output folder")
    add_run_options(ap, seed=False)
    ap.add_argument("--params", default=None, metavar="FILE.yaml",
                    help="the plant, also the law's model (a DeltaParams YAML with its joint friction; default: the "
                         "paper's robot)")
    a = ap.parse_args(argv)
    if a.samples < 1:
        raise InputError(f"--samples: expected at least 1, got {a.samples}")
    gf = load_gains(a.gains, controller=a.controller) if a.gains else None
    replay_path(a, gf, a.gains)
    check_output_dir(a.out, "--out")
    t0 = time.perf_counter()
    samples = robust_samples(a.controller, a.scenario, a.samples, a.seed, a.gains, a.duration, a.trajectory, a.start,
                             a.disturbance, a.disturbance_scale, drive_overrides(a),
                             DeltaParams.from_yaml(a.params) if a.params else None)
    q = quantiles(samples)
    label = Path(a.gains).stem if a.gains else "default gains"
    print(f"{a.controller} ({label}), scenario {a.scenario}, {a.samples} samples (seed {a.seed}), "
          f"{a.duration:g} s horizon each (computed in {time.perf_counter() - t0:.1f} s of wall time)")
    print(format_table(shown_quantiles(q)))
    out = Path(a.out)
    stem = f"{a.controller}-s{a.scenario}-{label.replace(' ', '_')}"
    write_text_atomic(out / f"{stem}.csv", samples.to_csv(index=False))
    write_text_atomic(out / f"{stem}-quantiles.csv", q.to_csv(index=False))
    png = histogram(samples, out / f"{stem}.png", f"{a.controller} ({label}), scenario {a.scenario}")
    print(f"wrote {out / f'{stem}.csv'}\nwrote {out / f'{stem}-quantiles.csv'}\nwrote {png}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
