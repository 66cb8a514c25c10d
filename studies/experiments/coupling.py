"""coupling: how much one joint's gains move the other joints' cost (why the default sampler tunes joint by joint)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from controllers import get_controller
from studies.experiments.common import Config
from tuning.objective import Objective
from tuning.space import SPACES


def exp_coupling(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """coupling: BSMC, scenario 2, from the default gains: each gain of one joint doubled in turn, the change of
    every joint's ISE and peak |tau| against the default gains' run.

    Parameters
    ----------
    cfg : Config
        quick: joint 1 only.

    Returns
    -------
    title : str
        The table's title.
    table : pandas.DataFrame
        One row per changed gain: the relative change of each joint's ISE and peak torque.
    notes : list of str
        The largest change of the changed joint's own ISE against the largest of the others'.
    """
    obj = Objective("bsmc", (2,))
    obj.baseline()
    sc = obj.scenario(2)
    base_gains = get_controller("bsmc").default_gains()

    def run(g):
        r = obj.loop(sc).run(g, sc, obj.start, obj.duration, dt=1e-3)
        return np.asarray(r.ise, float), np.abs(np.asarray(r.tau_cmd, float)).max(axis=0)

    ise0, peak0 = run(base_gains)
    rows, own, other, own_peak, other_peak = [], [], [], [], []
    for j in ((0,) if cfg.quick else (0, 1, 2)):
        for gain in SPACES["bsmc"]:
            v = list(getattr(base_gains, gain))
            v[j] *= 2.0
            ise, peak = run(dataclasses.replace(base_gains, **{gain: tuple(v)}))
            d_ise, d_peak = ise / ise0 - 1.0, peak / peak0 - 1.0
            rows.append({"changed": f"{gain}_{j + 1} x2",
                         **{f"ise_{k + 1} change [%]": 100 * d_ise[k] for k in range(3)},
                         **{f"peak_{k + 1} change [%]": 100 * d_peak[k] for k in range(3)}})
            own.append(abs(d_ise[j]))
            other.extend(abs(d_ise[k]) for k in range(3) if k != j)
            own_peak.append(abs(d_peak[j]))
            other_peak.extend(abs(d_peak[k]) for k in range(3) if k != j)
    notes = [f"the changed joint's own ISE moved {100 * min(own):.1f}-{100 * max(own):.1f} %, the other joints' "
             f"{100 * min(other):.2f}-{100 * max(other):.1f} %; peak |tau|: own {100 * min(own_peak):.1f}-"
             f"{100 * max(own_peak):.1f} %, others' {100 * min(other_peak):.2f}-{100 * max(other_peak):.1f} %"]
    title = ("coupling: BSMC, scenario 2 from home, 1 ms replay (ode): one gain of one joint doubled from the "
             "default gains; change of each joint's ISE and peak |tau_cmd| against the default gains' run")
    return title, pd.DataFrame(rows), notes
