"""default-gains: the grid search behind the default PD and backstepping gains."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pandas as pd

from controllers import BSPGains, PDGains
from controllers.closed_loop import ClosedLoop, SimulationError
from studies.experiments.common import Config

PAPER_TIMES = {"pd": (0.9, 0.9, 0.9), "bsp": (0.3, 0.6, 0.6)}  # s, the paper's convergence times
PD_GRID = {"kp": (300.0, 600.0, 1000.0, 2000.0), "kd": (10.0, 20.0, 40.0, 80.0, 100.0, 110.0)}
BSP_GRID = (5.0, 8.0, 10.0, 15.0, 20.0, 25.0)
QUICK_PD_GRID = {"kp": (300.0, 600.0), "kd": (80.0, 100.0)}
QUICK_BSP_GRID = (10.0, 20.0, 25.0)


def pd_candidates(quick: bool) -> list[PDGains]:
    """The PD grid: every (Kp, Kd) of `PD_GRID` (quick: `QUICK_PD_GRID`), the same on every joint.

    Parameters
    ----------
    quick : bool
        Use the reduced grid.

    Returns
    -------
    list of PDGains
    """
    grid = QUICK_PD_GRID if quick else PD_GRID
    return [PDGains(kp=(kp,) * 3, kd=(kd,) * 3) for kp, kd in itertools.product(grid["kp"], grid["kd"])]


def bsp_candidates(quick: bool) -> list[BSPGains]:
    """The backstepping grid: c1, c2 per joint group, joint 1 gets (a1, a2), joints 2 and 3 share (b1, b2).

    Parameters
    ----------
    quick : bool
        Use the reduced grid (`QUICK_BSP_GRID` instead of `BSP_GRID`).

    Returns
    -------
    list of BSPGains
    """
    grid = QUICK_BSP_GRID if quick else BSP_GRID
    return [BSPGains(c1=(a1, b1, b1), c2=(a2, b2, b2)) for a1, a2, b1, b2 in itertools.product(grid, repeat=4)]


def describe(gains) -> str:
    """The gains in one line, as the table prints them.

    Parameters
    ----------
    gains : PDGains or BSPGains
        A candidate.

    Returns
    -------
    str
        "Kp = 600, Kd = 100" (joint 1's PD gains: the grid sets all joints alike) or "c1 = (...), c2 = (...)".
    """
    if isinstance(gains, PDGains):
        return f"Kp = {gains.kp[0]:g}, Kd = {gains.kd[0]:g}"
    return f"c1 = ({', '.join(f'{v:g}' for v in gains.c1)}), c2 = ({', '.join(f'{v:g}' for v in gains.c2)})"


def grid_search(controller: str, candidates: list, paper: tuple[float, ...]) -> pd.DataFrame:
    """Convergence times of every candidate, ranked by their distance to the paper's.

    Scenario 1 from home, 10 s, reduced DAE: from tracked runs, which read the joint errors on the same
    1 ms grid (same integrator) as run(dt=1e-3).metrics().

    Parameters
    ----------
    controller : str
        "pd" or "bsp".
    candidates : list of Gains
        The grid.
    paper : tuple of 3 float
        The paper's convergence times, s.

    Returns
    -------
    pandas.DataFrame
        One row per candidate, best first: rank (by the max over joints of |t - paper|, ties by the sum), the
        gains, conv 1..3 [s] (NaN: never, or the run failed), the two distances [s], rank by sum, and the
        Gains object in `_g`.
    """
    loop = ClosedLoop(controller)
    rows = []
    for g in candidates:
        try:
            conv = loop.run(g, scenario=1, track=True).convergence
        except SimulationError:
            conv = np.full(3, np.nan)
        d = np.abs(np.where(np.isnan(conv), np.inf, conv) - np.asarray(paper))
        rows.append({"gains": describe(g), "conv 1 [s]": conv[0], "conv 2 [s]": conv[1], "conv 3 [s]": conv[2],
                     "max |t - paper| [s]": float(np.max(d)), "sum |t - paper| [s]": float(np.sum(d)), "_g": g})
    keys = ["max |t - paper| [s]", "sum |t - paper| [s]"]
    df = pd.DataFrame(rows).sort_values(keys, kind="stable").reset_index(drop=True)
    pairs = list(zip(df[keys[0]], df[keys[1]], strict=True))
    df.insert(0, "rank", [pairs.index(k) + 1 for k in pairs])  # equal distances share the better rank
    df["rank by sum"] = df[keys[1]].rank(method="min").astype(int)
    return df


def exp_default_gains(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """default-gains: the grid search behind the default PD and backstepping gains.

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
    from controllers import get_controller

    tables, notes = [], []
    for controller, candidates in (("pd", pd_candidates(cfg.quick)), ("bsp", bsp_candidates(cfg.quick))):
        t0 = time.perf_counter()
        df = grid_search(controller, candidates, PAPER_TIMES[controller])
        took = time.perf_counter() - t0
        default = describe(get_controller(controller).default_gains())
        df["default"] = np.where(df["gains"] == default, "yes", "")
        shown = df[(df["rank"] <= 5) | (df["default"] == "yes")].copy()
        # the README's own measure, on the rows shown: SimResult.metrics()["convergence_time"] of a 1 ms replay
        loop = ClosedLoop(controller)
        same = []
        conv_cols = ["conv 1 [s]", "conv 2 [s]", "conv 3 [s]"]
        for g, tracked in zip(shown["_g"], shown[conv_cols].to_numpy(float), strict=True):
            m = loop.run(g, scenario=1, dt=1e-3).metrics()["convergence_time"].to_numpy()
            same.append("yes" if np.allclose(m, tracked, atol=1e-9, equal_nan=True) else f"no: {np.round(m, 4)}")
        shown["= metrics()"] = same
        shown.insert(0, "controller", controller)
        tables.append(shown.drop(columns="_g"))
        d = df[df["default"] == "yes"]
        where = (f"rank {int(d['rank'].iloc[0])} of {len(df)} (rank {int(d['rank by sum'].iloc[0])} by the sum alone)"
                 if len(d) else "not in the grid")
        top = df.iloc[0]
        notes.append(f"{controller}: {len(df)} runs in {took:.1f} s; paper {PAPER_TIMES[controller]} s; best "
                     f"{top['gains']} (max |t - paper| {top['max |t - paper| [s]']:.3f} s); the project's default "
                     f"{default}: {where}")
    title = ("default-gains: grid search, scenario 1 from home, 10 s, reduced DAE (ClosedLoop's default); "
             "convergence = last entry into the 2 mrad band per joint, from tracked runs on the 1 ms grid; ranked by "
             "the max over joints of |t - paper's t|, ties by the sum; top 5 and the project's default"
             + (" (--quick: reduced grid)" if cfg.quick else ""))
    notes.append("PD: Kp x Kd, the same on every joint; backstepping: c1, c2 per joint group (joint 1; joints 2-3). "
                 "Equal distances share a rank: with the exact model the backstepping error dynamics depend on c1 + c2 "
                 "and c1 c2 only, so swapping c1 and c2 of a group gives the same times.")
    notes.append("= metrics(): a dt=1e-3 replay's SimResult.metrics()['convergence_time'] gives the same times "
                 "(yes), or those it gives.")
    return title, pd.concat(tables, ignore_index=True), notes

