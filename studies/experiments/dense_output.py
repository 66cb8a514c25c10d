"""dense-output: the project's compiled output stage against the code it replaced."""

from __future__ import annotations

import statistics
from collections.abc import Callable

import numpy as np
import pandas as pd

from controllers.closed_loop import ClosedLoop
from model.scenarios import LoopSettings, get_scenario
from studies.experiments.common import Config, measure, spread


class OutputStage(dict):
    """Stands in for a ClosedLoop's `_outputs_maps` (grid size -> its mapped output Function).

    run() asks it for the Function of its grid size and calls it on (t, X, Z, p), so the run is the
    project's own, SimResult included, with only the output stage swapped.

    Parameters
    ----------
    stage : callable
        (n, t, X, Z, p) -> the output arrays, as the mapped Function returns them.
    """

    def __init__(self, stage: Callable) -> None:
        super().__init__()
        self.stage = stage

    def get(self, n, default=None):
        """The output stage for a grid of n points.

        Parameters
        ----------
        n : int
            Grid points.
        default : object, optional
            Ignored (dict.get's signature).

        Returns
        -------
        callable
            (t, X, Z, p) -> the output arrays.
        """
        return lambda t, X, Z, p: self.stage(n, t, X, Z, p)


def exp_dense_output(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """dense-output: a 1 kHz BSMC run with the project's output stage, the one it replaced and a Python loop.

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
    dt, T = 1e-3, 1.0 if cfg.quick else 10.0
    sc = get_scenario(2)
    loops = {k: ClosedLoop("bsmc", LoopSettings(formulation="reduced")) for k in ("old", "point", "project")}
    outputs = loops["project"].outputs  # the same Function in every loop

    def old_stage(n, t, X, Z, p):  # the replaced code of controllers/closed_loop.py, verbatim
        return outputs.map(n)(t, X, Z, np.repeat(p[:, None], n, axis=1))

    def point_stage(n, t, X, Z, p):  # (n_out, n) arrays, as run() turns the map's DMs into arrays
        outs = [outputs(t[i], X[:, i], Z[:, i], p) for i in range(n)]
        return [np.column_stack([np.asarray(o[k]).ravel() for o in outs]) for k in range(outputs.n_out())]

    loops["old"]._outputs_maps = OutputStage(old_stage)
    loops["point"]._outputs_maps = OutputStage(point_stage)
    n_points = int(round(T / dt)) + 1
    labels = {
        "old": "old: interpreted outputs.map(n) built in every run, p repeated (the code it replaced)",
        "point": f"per-point Python loop over loop.outputs ({n_points:,} calls)",
        "project": "project: compiled outputs, mapped once per grid size",
    }
    g = loops["project"].gains_cls()
    cases = {labels[k]: (lambda lp=lp: lp.run(g, sc, duration=T, dt=dt)) for k, lp in loops.items()}
    loop = loops["project"]
    F = loop.integrator(T, dt)  # the integrator run(dt=1e-3) uses

    def integrate():
        p = loop.parameters(g, sc)
        x0, z0, _ = loop.initial_state("home", p)
        out = F(x0=x0, z0=z0, p=p)
        X = np.hstack([x0[:, None], np.asarray(out["xf"])])
        Z = np.hstack([z0[:, None], np.asarray(out["zf"])])
        return np.linspace(0.0, T, X.shape[1]), X, Z, p

    cases["the integrator call alone (1 kHz output grid, no outputs)"] = integrate
    times = measure(cases, cfg.repeat)
    ref = loops["project"].run(g, sc, duration=T, dt=dt)
    t, X, Z, p = integrate()
    omap = loop._outputs_maps[n_points]  # the project's compiled map, built by the runs above
    stages = {"old": old_stage, "point": point_stage, "project": lambda n, t, X, Z, p: omap(t, X, Z, p)}
    stage_times = measure({k: (lambda f=f: [np.asarray(v) for v in f(n_points, t, X, Z, p)])
                           for k, f in stages.items()}, cfg.repeat)
    fields = ("theta", "dtheta", "theta_ref", "tau", "tau_cmd", "p", "p_ref", "d")
    base = statistics.median(times[labels["old"]])
    rows = []
    for k, ts in times.items():
        row: dict[str, object] = {"variant": k}
        row.update(spread(ts, base, "ms", 1e3))
        key = next((key for key, label in labels.items() if label == k), None)
        if key is not None:
            r = loops[key].run(g, sc, duration=T, dt=dt)
            row["output stage median [ms]"] = 1e3 * statistics.median(stage_times[key])
            row["max |result - project's|"] = max(float(np.max(np.abs(getattr(r, f) - getattr(ref, f))))
                                                  for f in fields)
        rows.append(row)
    title = (f"dense-output: BSMC, scenario 2, one {T:g}-s run with 1 kHz output ({n_points:,} points), reduced DAE "
             f"(IDAS, JIT -O1), {cfg.repeat} repeats; the whole ClosedLoop.run(dt=1e-3), SimResult included, "
             "with only the output stage swapped; ratio: against the old code")
    notes = ["The old code mapped the interpreted `outputs` Function over the grid with `outputs.map(n)`, built "
             "anew in every run; it did not loop over points in Python.",
             "output stage: the outputs alone, from one integrator result; result: every SimResult array."]
    return title, pd.DataFrame(rows), notes

