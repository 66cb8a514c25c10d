"""idas-options: the same run with one IDAS option changed at a time."""

from __future__ import annotations

import statistics

import casadi as ca
import numpy as np
import pandas as pd

from controllers.closed_loop import SimulationError
from studies.experiments.common import (
    Config,
    bsmc_case,
    build_integrator,
    call,
    casadi_options,
    last_line,
    measure,
    spread,
)

IDAS_VARIANTS: dict[str, dict] = {
    "default (project options)": {},
    "max_multistep_order 3": {"max_multistep_order": 3},
    "max_multistep_order 2": {"max_multistep_order": 2},
    "suppress_algebraic True": {"suppress_algebraic": True},
    "linear_solver qr (CasADi's default, explicit)": {"linear_solver": "qr"},
    "linear_solver csparse": {"linear_solver": "csparse"},
    "linear_solver lapacklu": {"linear_solver": "lapacklu"},
    "quad_err_con True": {"quad_err_con": True},
    "newton_scheme gmres": {"newton_scheme": "gmres"},
}


def exp_idas_options(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """idas-options: one BSMC run with one IDAS option changed at a time, against the project's options.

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
    c = bsmc_case("reduced")
    Fs: dict[str, ca.Function] = {}
    failed: dict[str, str] = {}
    xf: dict[str, np.ndarray] = {}
    steps: dict[str, int] = {}
    for label, extra in IDAS_VARIANTS.items():
        solver = extra.get("linear_solver")
        if solver is not None and not ca.has_linsol(solver):
            failed[label] = f"CasADi has no linear solver plugin {solver!r}"
            continue
        try:
            F = build_integrator(c.loop, casadi_options(c.loop, **extra))
            xf[label] = call(F, c)
        except (RuntimeError, SimulationError) as exc:
            failed[label] = last_line(exc)
            continue
        Fs[label] = F
        steps[label] = int(F.stats().get("nsteps", -1))
    base = next(iter(IDAS_VARIANTS))
    runs = measure({k: (lambda F=F: call(F, c)) for k, F in Fs.items()}, cfg.repeat) if base in Fs else {}
    rows = []
    for label in IDAS_VARIANTS:
        row: dict[str, object] = {"variant": label}
        if label in failed or base not in Fs:
            row["status"] = f"failed: {failed.get(label, 'the default failed')}"
        else:
            row.update(spread(runs[label], statistics.median(runs[base]), "ms", 1e3))
            row["steps"] = steps[label]
            row["max |x(10 s) - default|"] = float(np.max(np.abs(xf[label] - xf[base])))
            row["status"] = "ok"
        rows.append(row)
    title = (f"idas-options: BSMC, scenario 2, one 10-s run, reduced DAE (IDAS), JIT -O1 (from the JIT cache), one "
             f"option changed at a time, {cfg.repeat} runs each; ratio: against the default")
    notes = ["default: the project's options (reltol 1e-6, abstol 1e-8, calc_ic, ...) and CasADi's own defaults "
             f"(CasADi {ca.__version__}: max_multistep_order 5, linear_solver qr, newton_scheme direct).",
             "x is [theta, theta'] at t = 10 s (rad, rad/s); steps: IDAS steps of the run."]
    return title, pd.DataFrame(rows), notes

