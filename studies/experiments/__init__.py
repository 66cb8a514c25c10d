"""`python -m studies.experiments NAME [NAME ...]`: the README's one-off speed and design figures, reproducible.

Experiments (`all` runs every one, in this order):

- jit-flags: BSMC, scenario 2, one 10-s run, `reduced` DAE (IDAS): JIT at -O1 (the project's
  flags), -O2, -O3 -march=native, and interpreted. Build time with a cold JIT cache (an empty
  DELTA_JIT_CACHE per build) and run time.
- idas-options: the same run with one IDAS option changed at a time, against the project's options.
- batching: 8 BSMC gain sets (scenario 2, `ode`, CVODES) in one `integrator.map(8, "thread", 2)`
  call against a Python loop of 8 integrator calls.
- dense-output: BSMC, scenario 2, a 10-s run with 1 kHz output: the project's compiled output
  Function mapped once per grid size (`ClosedLoop.run(dt=1e-3)`) against the code it replaced
  (an interpreted `outputs.map(n)` built in every run) and a per-point Python loop.
- journal: trials/s of a 200-trial BSMC study (scenario 2, TPE, seed 0) on the project's journal
  file against stock Optuna's JournalFileBackend; 1 worker in this process (--two-workers: and 2
  forked worker processes on one study).
- coupling: BSMC, scenario 2: each gain of one joint doubled from the default gains in turn, and
  the change of every joint's ISE and peak torque (why the default sampler tunes joint by joint).
- identify: studies.identify on 20 simulated figure-eight logs of a known robot (0.3 kg payload, I_ly x 1.2,
  joint friction): each parameter's error, the 2-sigma coverage, the residual on a held-out circle log.
- default-gains: the grid search behind the default PD and backstepping gains (scenario 1 from home),
  ranked by the distance of the convergence times to the paper's.

Every time is a median over --repeat runs in this process, with min and max, the variants
interleaved round by round after one warm-up call each; each table names its baseline, measured
in the same run, and `ratio` is against it. Nothing here asserts a time.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import casadi as ca
import optuna
import pandas as pd

from model.dae import jit_status
from model.errors import InputError
from studies.experiments.batching import exp_batching
from studies.experiments.common import Config
from studies.experiments.coupling import exp_coupling
from studies.experiments.default_gains import exp_default_gains
from studies.experiments.dense_output import exp_dense_output
from studies.experiments.idas_options import exp_idas_options
from studies.experiments.identify import exp_identify
from studies.experiments.jit_flags import exp_jit_flags
from studies.experiments.journal import exp_journal
from tuning.cli import ArgumentParser
from tuning.tables import format_table

__all__ = ["EXPERIMENTS", "Config", "exp_batching", "exp_coupling", "exp_default_gains", "exp_dense_output",
           "exp_idas_options", "exp_identify", "exp_jit_flags", "exp_journal", "header", "main", "selected"]

EXPERIMENTS: dict[str, Callable[[Config], tuple[str, pd.DataFrame, list[str]]]] = {
    "jit-flags": exp_jit_flags,
    "idas-options": exp_idas_options,
    "batching": exp_batching,
    "dense-output": exp_dense_output,
    "journal": exp_journal,
    "coupling": exp_coupling,
    "default-gains": exp_default_gains,
    "identify": exp_identify,
}


def selected(names: list[str]) -> list[str]:
    """The experiments to run, in the order given, each once.

    Parameters
    ----------
    names : list of str
        Keys of `EXPERIMENTS`, or "all" for every one in their order.

    Returns
    -------
    list of str
    """
    out: list[str] = []
    for name in names:
        for n in (EXPERIMENTS if name == "all" else [name]):
            if n not in out:
                out.append(n)
    return out


def header(cfg: Config, names: list[str]) -> str:
    """The first line printed: the experiments, the JIT state, the versions, the machine and its load.

    Parameters
    ----------
    cfg : Config
        The run configuration (repeats, quick).
    names : list of str
        The experiments to run.

    Returns
    -------
    str
    """
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return (f"studies.experiments {' '.join(names)}: {jit_status()}; CasADi {ca.__version__}, Optuna "
            f"{optuna.__version__}, Python {platform.python_version()}; {os.cpu_count()} CPUs, load average {load}; "
            f"repeat {cfg.repeat}" + ("; --quick" if cfg.quick else ""))


def main(argv: list[str] | None = None) -> int:
    """Run the named experiments and print their tables.

    Parameters
    ----------
    argv : list of str or None, optional
        The command's arguments; None: sys.argv[1:].

    Returns
    -------
    int
        0.

    Raises
    ------
    InputError
        If --repeat or --trials is too small.
    SystemExit
        With code 2, from the argument parser, for an unknown experiment or flag.
    """
    ap = ArgumentParser(prog="python -m studies.experiments", description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+", metavar="NAME", choices=[*EXPERIMENTS, "all"],
                    help=f"experiments to run: {', '.join(EXPERIMENTS)}, or all")
    ap.add_argument("--repeat", type=int, default=7,
                    help="timed repeats per variant (journal: at most 5, with 2 workers 3)")
    ap.add_argument("--quick", action="store_true",
                    help="tiny sizes for a smoke test: reduced grids, no -O2, a 1-s dense run, 12 trials")
    ap.add_argument("--trials", type=int, default=None, help="trials per journal study (default 200, quick 12)")
    ap.add_argument("--two-workers", action="store_true",
                    help="journal: also 2 forked worker processes on one study (about a minute more)")
    a = ap.parse_args(argv)
    for flag, v in (("--repeat", a.repeat), ("--trials", a.trials)):
        if v is not None and v < 1:
            raise InputError(f"{flag}: expected at least 1, got {v}")
    trials = a.trials or (12 if a.quick else 200)
    if trials < 2:
        raise InputError(f"--trials: expected at least 2 (the baseline and one sampled trial), got {trials}")
    cfg = Config(repeat=a.repeat, quick=a.quick, trials=trials, two_workers=a.two_workers)
    names = selected(a.names)
    print(header(cfg, names), flush=True)
    for name in names:
        t0 = time.perf_counter()
        title, df, notes = EXPERIMENTS[name](cfg)
        print(f"\n{title}")
        print(format_table(df, nan="-"))
        for line in notes:
            print(f"  {line}")
        print(f"  ({name}: {time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"\n{jit_status()}")
    return 0

