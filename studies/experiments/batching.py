"""batching: 8 gain sets in one mapped integrator call against a Python loop."""

from __future__ import annotations

import os
import statistics

import numpy as np
import pandas as pd

from controllers.closed_loop import ClosedLoop
from model.scenarios import LoopSettings, get_scenario
from studies.experiments.common import Config, measure, spread


def batching_gains(loop: ClosedLoop, n: int = 8, seed: int = 0) -> list:
    """Gain sets near the defaults: the defaults, then the defaults with every entry scaled at random.

    Parameters
    ----------
    loop : ClosedLoop
        Its gains class gives the defaults.
    n : int, optional
        How many sets.
    seed : int, optional
        Seed of the factors, exp(U(-0.5, 0.5)), in [0.6, 1.65].

    Returns
    -------
    list of Gains
    """
    base = loop.gains_cls().vector()
    rng = np.random.default_rng(seed)
    ks = [base] + [base * np.exp(rng.uniform(-0.5, 0.5, base.size)) for _ in range(n - 1)]
    return [loop.gains_cls.from_vector(k) for k in ks]


def exp_batching(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """batching: 8 BSMC gain sets in one mapped integrator call against a Python loop of 8 calls.

    Parameters
    ----------
    cfg : Config
        Repeats and sizes.

    Returns
    -------
    title : str
        The table's title, naming the setup and the baseline of `ratio`.
    table : pandas.DataFrame
        One row per variant.
    notes : list of str
        Lines printed under the table.
    """
    n = 8
    loop = ClosedLoop("bsmc", LoopSettings(formulation="ode"))
    sc = get_scenario(2)
    F = loop.integrator(10.0)  # the project's own integrator (CVODES, JIT)
    P = np.column_stack([loop.parameters(g, sc) for g in batching_gains(loop, n)])
    X0 = np.column_stack([loop.initial_state("home", P[:, j])[0] for j in range(n)])
    z0 = np.zeros((0, n))
    threads, serial = F.map(n, "thread", 2), F.map(n)

    def python_loop():
        return np.column_stack([np.asarray(F(x0=X0[:, j], z0=z0[:, j], p=P[:, j])["xf"]).ravel() for j in range(n)])

    cases = {
        f"Python loop of {n} calls": python_loop,
        f'integrator.map({n}, "thread", 2), one call': lambda: np.asarray(threads(x0=X0, z0=z0, p=P)["xf"]),
        f"integrator.map({n}) (serial), one call": lambda: np.asarray(serial(x0=X0, z0=z0, p=P)["xf"]),
    }
    ref = python_loop()
    diffs = {k: float(np.max(np.abs(fn() - ref))) for k, fn in cases.items()}
    times = measure(cases, cfg.repeat)
    base = statistics.median(times[next(iter(cases))])
    rows = []
    for k, ts in times.items():
        row: dict[str, object] = {"variant": k}
        row.update(spread([t / n for t in ts], base / n, "ms per run", 1e3))
        row["total median [ms]"] = 1e3 * statistics.median(ts)
        row["max |x(10 s) - loop|"] = diffs[k]
        rows.append(row)
    title = (f"batching: {n} BSMC gain sets (the defaults and 7 random scalings), scenario 2, one 10-s run each, "
             f"ode formulation (CVODES, JIT -O1), no dense output, {cfg.repeat} repeats; "
             "ratio: against the Python loop")
    return title, pd.DataFrame(rows), [f"{os.cpu_count()} CPUs; x is [theta, theta'] at t = 10 s (rad, rad/s)."]

