"""jit-flags: the integrator built with other JIT compiler flags, and interpreted."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from model.errors import RunError
from studies.experiments.common import (
    Config,
    bsmc_case,
    build_integrator,
    call,
    casadi_options,
    jit_cache,
    last_line,
    measure,
    spread,
)

JIT_VARIANTS: dict[str, list[str] | None] = {
    "JIT -O1 (project default)": ["-O1"],
    "JIT -O2": ["-O2"],
    "JIT -O3 -march=native": ["-O3", "-march=native"],
    "interpreted (no JIT)": None,
}


def exp_jit_flags(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """jit-flags: build and run times of the integrator at other JIT compiler flags, and interpreted.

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

    Raises
    ------
    RunError
        If the baseline (JIT -O1) build fails twice.
    """
    c = bsmc_case("reduced")
    builds: dict[str, list[float]] = {k: [] for k in JIT_VARIANTS}
    objects: dict[str, int] = {}
    Fs: dict[str, ca.Function] = {}
    failed: dict[str, str] = {}
    variants = {k: v for k, v in JIT_VARIANTS.items() if not (cfg.quick and v == ["-O2"])}  # quick: 2 compiles
    with tempfile.TemporaryDirectory(prefix="delta-exp-jit-") as tmp:
        for r in range(cfg.repeat):
            for i, (label, flags) in enumerate(variants.items()):
                if label in failed:
                    continue
                cache = Path(tmp) / f"cache-{r}-{i}"
                cache.mkdir()
                with jit_cache(cache):
                    opts = casadi_options(c.loop, jit=flags is not None, flags=flags)
                    t0 = time.perf_counter()
                    try:
                        try:
                            Fs[label] = build_integrator(c.loop, opts)
                        except RuntimeError:  # a rare failure under load: one more try
                            t0 = time.perf_counter()
                            Fs[label] = build_integrator(c.loop, opts)
                    except RuntimeError as exc:
                        failed[label] = last_line(exc)
                        continue
                    builds[label].append(time.perf_counter() - t0)
                objects[label] = len(list(cache.glob("*.o")))
    base = next(iter(JIT_VARIANTS))
    if base in failed:  # every ratio is against it: nothing to report
        raise RunError(f"jit-flags: the {base} build failed twice ({failed[base]})")
    ok = {k: F for k, F in Fs.items() if k not in failed}
    xf = {k: call(F, c) for k, F in ok.items()}
    runs = measure({k: (lambda F=F: call(F, c)) for k, F in ok.items()}, cfg.repeat)
    rows = []
    for label in variants:
        row: dict[str, object] = {"variant": label}
        if label in failed:
            row["status"] = f"failed: {failed[label]}"
            rows.append(row)
            continue
        row.update(spread(builds[label], statistics.median(builds[base]), "s", 1.0, "build"))
        row.update(spread(runs[label], statistics.median(runs[base]), "ms", 1e3, "run"))
        row["objects compiled"] = objects[label]
        row["max |x(10 s) - x_O1|"] = float(np.max(np.abs(xf[label] - xf[base])))
        row["status"] = "ok"
        rows.append(row)
    title = (f"jit-flags: BSMC, scenario 2, one 10-s run, reduced DAE (IDAS), default gains; build = the integrator "
             f"(ca.integrator, JIT compile included) with an empty JIT cache per build, {cfg.repeat} builds and "
             f"{cfg.repeat} runs per variant; run = one integrator call, no dense output; ratio: against JIT -O1")
    notes = ["x is [theta, theta'] at t = 10 s (rad, rad/s): the variants compute the same run.",
             "objects compiled: object files the compiler wrapper stored in that build's cache (0 = no compile)."]
    return title, pd.DataFrame(rows), notes

