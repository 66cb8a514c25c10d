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
    repeat: int = 7
    quick: bool = False
    trials: int = 200
    two_workers: bool = False


# ---------------------------------------------------------------------------- timing
def measure(cases: dict[str, Callable[[], object]], repeat: int, warm: bool = True) -> dict[str, list[float]]:
    """Wall times in s per case: one warm-up call each, then `repeat` rounds, each calling every case once."""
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
    """median, min, max of ts (s) in `unit`, and median / base (base in s; NaN without one)."""
    med = statistics.median(ts)
    p = f"{prefix} " if prefix else ""
    return {f"{p}median [{unit}]": scale * med, f"{p}min [{unit}]": scale * min(ts),
            f"{p}max [{unit}]": scale * max(ts), f"{p}ratio": med / base if base else np.nan}


def last_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[-1].strip() if text else exc.__class__.__name__


# ---------------------------------------------------------------------------- integrators
@dataclass
class Case:
    """BSMC, default gains, scenario 2 from home, 10 s: the loop and the integrator inputs."""

    loop: ClosedLoop
    p: np.ndarray
    x0: np.ndarray
    z0: np.ndarray


def bsmc_case(formulation: str, scenario: int = 2) -> Case:
    loop = ClosedLoop("bsmc", LoopSettings(formulation=formulation))
    p = loop.parameters(loop.gains_cls(), get_scenario(scenario))
    x0, z0, _ = loop.initial_state("home", p)
    return Case(loop, p, x0, z0)


def casadi_options(loop: ClosedLoop, jit: bool = True, flags: list[str] | None = None, **extra) -> dict:
    """The options the project's make_integrator hands CasADi for this loop (IntegratorOptions.casadi(),
    without calc_ic for CVODES), with other JIT compiler flags and extra integrator options."""
    opts = loop.options.casadi(jit=jit)
    if jit and flags is not None:
        opts["jit_options"] = {**opts["jit_options"], "flags": list(flags)}
    if loop.form.nz == 0:
        opts.pop("calc_ic", None)
    opts.update(extra)
    return opts


def build_integrator(loop: ClosedLoop, opts: dict, grid: tuple[float, ...] = (10.0,)) -> ca.Function:
    """ca.integrator on the closed loop's DAE, as model.dae.make_integrator builds it (the same name, DAE,
    grid and options, built inside its JIT folder) but without its fallback to the interpreted graph: a
    variant that does not compile or build raises here and is reported as failed, not timed interpreted.
    The DAE dict is `loop._dae`, the one ClosedLoop.integrator passes to make_integrator."""
    solver = "idas" if loop.form.nz > 0 else "cvodes"
    folder = opts.get("jit_options", {}).get("directory") if opts.get("jit") else None
    with contextlib.chdir(folder) if folder else contextlib.nullcontext():
        return ca.integrator(f"cl_{loop.controller.replace('-', '_')}", solver, loop._dae, 0.0, list(grid), opts)


@contextlib.contextmanager
def jit_cache(folder: Path):
    """DELTA_JIT_CACHE (read by model/jit_cache.py, the compiler wrapper) set to folder meanwhile."""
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
    """One integrator call; raises SimulationError when the solver fails or reports a failure."""
    try:
        out = F(x0=c.x0, z0=c.z0, p=c.p)
    except RuntimeError as exc:
        raise SimulationError(last_line(exc)) from None
    st = F.stats()
    if not st.get("success", True):
        raise SimulationError(str(st.get("return_status", "failed")))
    return np.asarray(out["xf"]).ravel()

