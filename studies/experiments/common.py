"""What the experiments share: the run configuration, timing and the integrator cases."""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from controllers.closed_loop import ClosedLoop, SimulationError
from model.scenarios import LoopSettings, get_scenario


@dataclass
class Config:
    """What `python -m studies.experiments` was asked for.

    Parameters
    ----------
    repeat : int, optional
        Timed repeats per variant.
    quick : bool, optional
        Tiny sizes, for a smoke test.
    trials : int, optional
        Trials per journal study.
    two_workers : bool, optional
        journal: also time 2 forked worker processes.
    """

    repeat: int = 7
    quick: bool = False
    trials: int = 200
    two_workers: bool = False


# ---------------------------------------------------------------------------- timing
def measure(cases: dict[str, Callable[[], object]], repeat: int, warm: bool = True) -> dict[str, list[float]]:
    """Wall times of some callables, interleaved round by round.

    Parameters
    ----------
    cases : dict of str to callable
        Label -> a call without arguments.
    repeat : int
        Rounds; each calls every case once.
    warm : bool, optional
        Call each case once before the first round.

    Returns
    -------
    dict of str to list of float
        Label -> `repeat` wall times, s.
    """
    if warm:
        for fn in cases.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeat):
        for k, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def spread(ts: list[float], base: float | None, unit: str, scale: float, prefix: str = "") -> dict[str, float]:
    """The table columns of some timings: median, min, max and the ratio of the median to a baseline.

    Parameters
    ----------
    ts : list of float
        Times, s.
    base : float or None
        The baseline's median, s; None or 0: the ratio is NaN.
    unit : str
        The printed unit, e.g. "ms".
    scale : float
        Factor from s to `unit`.
    prefix : str, optional
        Put before each column name.

    Returns
    -------
    dict of str to float
        "median [unit]", "min [unit]", "max [unit]" and "ratio" (dimensionless), each with the prefix.
    """
    med = statistics.median(ts)
    p = f"{prefix} " if prefix else ""
    return {f"{p}median [{unit}]": scale * med, f"{p}min [{unit}]": scale * min(ts),
            f"{p}max [{unit}]": scale * max(ts), f"{p}ratio": med / base if base else np.nan}


def last_line(exc: BaseException) -> str:
    """The last line of an exception's message (CasADi's carry a trace).

    Parameters
    ----------
    exc : BaseException
        The exception.

    Returns
    -------
    str
        That line, stripped; the exception type's name for an empty message.
    """
    text = str(exc).strip().splitlines()
    return text[-1].strip() if text else exc.__class__.__name__


# ---------------------------------------------------------------------------- integrators
@dataclass
class Case:
    """A closed loop and one run's integrator inputs.

    Parameters
    ----------
    loop : ClosedLoop
        The loop.
    p : numpy.ndarray
        The integrator parameters (controllers/layout.py).
    x0, z0 : numpy.ndarray
        Initial differential and algebraic states.
    """

    loop: ClosedLoop
    p: np.ndarray
    x0: np.ndarray
    z0: np.ndarray


def bsmc_case(formulation: str, scenario: int = 2) -> Case:
    """BSMC with its default gains from home, the case every timing experiment runs.

    Parameters
    ----------
    formulation : {"reduced", "lagrange", "ode"}
        The plant model.
    scenario : int, optional
        The scenario's number.

    Returns
    -------
    Case
    """
    loop = ClosedLoop("bsmc", LoopSettings(formulation=formulation))
    p = loop.parameters(loop.gains_cls(), get_scenario(scenario))
    x0, z0, _ = loop.initial_state("home", p)
    return Case(loop, p, x0, z0)


def casadi_options(loop: ClosedLoop, jit: bool = True, flags: list[str] | None = None, **extra) -> dict:
    """The options the project's make_integrator hands CasADi for this loop, with some changed.

    Parameters
    ----------
    loop : ClosedLoop
        The loop (its IntegratorOptions.casadi(); without calc_ic for CVODES).
    jit : bool, optional
        Compile the DAE.
    flags : list of str or None, optional
        Other JIT compiler flags; None: the project's.
    **extra
        Integrator options added or replaced.

    Returns
    -------
    dict
        The options for ca.integrator.
    """
    opts = loop.options.casadi(jit=jit)
    if jit and flags is not None:
        opts["jit_options"] = {**opts["jit_options"], "flags": list(flags)}
    if loop.form.nz == 0:
        opts.pop("calc_ic", None)
    opts.update(extra)
    return opts


def build_integrator(loop: ClosedLoop, opts: dict, grid: tuple[float, ...] = (10.0,)) -> ca.Function:
    """ca.integrator on the closed loop's DAE, as model.dae.make_integrator builds it, without its fallback.

    The same name, DAE (`loop._dae`, the one ClosedLoop.integrator passes to make_integrator), grid and
    options, built inside the JIT folder; but a variant that does not compile or build raises here and is
    reported as failed, not timed interpreted.

    Parameters
    ----------
    loop : ClosedLoop
        The loop.
    opts : dict
        Integrator options (`casadi_options`).
    grid : tuple of float, optional
        Output times, s.

    Returns
    -------
    casadi.Function
        The integrator.

    Raises
    ------
    RuntimeError
        If CasADi cannot build or compile it.
    """
    solver = "idas" if loop.form.nz > 0 else "cvodes"
    folder = opts.get("jit_options", {}).get("directory") if opts.get("jit") else None
    with contextlib.chdir(folder) if folder else contextlib.nullcontext():
        return ca.integrator(f"cl_{loop.controller.replace('-', '_')}", solver, loop._dae, 0.0, list(grid), opts)


@contextlib.contextmanager
def jit_cache(folder: Path):
    """Set DELTA_JIT_CACHE (read by model/jit_cache.py, the compiler wrapper) meanwhile, then restore it.

    Parameters
    ----------
    folder : pathlib.Path
        The cache folder to use.

    Yields
    ------
    None
    """
    old = os.environ.get("DELTA_JIT_CACHE")
    os.environ["DELTA_JIT_CACHE"] = str(folder)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("DELTA_JIT_CACHE", None)
        else:
            os.environ["DELTA_JIT_CACHE"] = old


def call(F: ca.Function, c: Case) -> np.ndarray:
    """One integrator call on a case.

    Parameters
    ----------
    F : casadi.Function
        The integrator.
    c : Case
        Its inputs.

    Returns
    -------
    numpy.ndarray
        The differential states at the last output time.

    Raises
    ------
    SimulationError
        If the solver fails or reports a failure.
    """
    try:
        out = F(x0=c.x0, z0=c.z0, p=c.p)
    except RuntimeError as exc:
        raise SimulationError(last_line(exc)) from None
    st = F.stats()
    if not st.get("success", True):
        raise SimulationError(str(st.get("return_status", "failed")))
    return np.asarray(out["xf"]).ravel()

