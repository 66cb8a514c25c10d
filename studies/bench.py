"""`python -m studies.bench`: build time, wall time per closed-loop run, tuning throughput.

Every figure is a median over repeated runs in this process, with the spread
(min-max). The last lines print the headline figures as `name: value`.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import optuna
import pandas as pd

from controllers import CONTROLLERS
from controllers.closed_loop import ClosedLoop
from model.dae import IntegratorOptions
from tuning.cli import ArgumentParser, run_cli
from tuning.objective import Objective, TrialFailed
from tuning.space import gains_to_params
from tuning.storage import open_storage
from tuning.study import make_sampler
from tuning.tables import format_table


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float, float]:
    """(median, min, max) wall time in s over `repeat` calls."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts), max(ts)


def bench_runs(repeat: int, jit: bool) -> pd.DataFrame:
    rows = []
    for name in CONTROLLERS:
        t0 = time.perf_counter()
        loop = ClosedLoop(name, options=IntegratorOptions(reltol=1e-6, abstol=1e-8, max_num_steps=200_000, jit=jit))
        loop.integrator(10.0)
        build = time.perf_counter() - t0
        for s in (1, 2):
            loop.run(scenario=s)  # warm
            med, lo, hi = timed(lambda loop=loop, s=s: loop.run(scenario=s), repeat)
            rows.append({"controller": name, "scenario": s, "jit": jit, "build [s]": build,
                         "median [ms]": 1e3 * med, "min [ms]": 1e3 * lo, "max [ms]": 1e3 * hi})
    return pd.DataFrame(rows)


def bench_build(repeat: int) -> pd.DataFrame:
    """Graph build of the model and each DAE formulation, and of one closed-loop integrator."""
    from model import DeltaRobot
    from model.dae import LagrangeDAE, ReducedDAE

    rows = []
    robot = DeltaRobot()
    rows.append({"what": "DeltaRobot (kinematics, Jacobians, reduced terms)",
                 "median [ms]": 1e3 * timed(DeltaRobot, repeat)[0]})
    for F in (ReducedDAE, LagrangeDAE):
        rows.append({"what": f"{F.name} DAE Functions", "median [ms]": 1e3 * timed(lambda F=F: F(robot), repeat)[0]})
    for form in ("reduced", "lagrange"):
        for jit in (False, True):
            def build(form=form, jit=jit):
                loop = ClosedLoop("bsmc", formulation=form, options=IntegratorOptions(jit=jit))
                loop.integrator(10.0)
            n = 1 if jit else repeat
            label = f"bsmc closed loop + IDAS, {form}, jit={jit}"
            rows.append({"what": label, "median [ms]": 1e3 * timed(build, n)[0]})
    return pd.DataFrame(rows)


def bench_tuning(n_trials: int) -> pd.DataFrame:
    """Trials/s of a single-scenario BSMC study (scenario 2, TPE) on three storages."""
    obj = Objective("bsmc", (2,))
    obj.baseline()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        storages = {
            "journal file (default)": lambda: open_storage(f"journal:{Path(tmp) / 'j.log'}"),
            "in-memory": lambda: None,
            "sqlite": lambda: open_storage(f"sqlite:///{Path(tmp) / 't.db'}"),
        }
        for label, make in storages.items():
            study = optuna.create_study(storage=make(), sampler=make_sampler("tpe", 0, False, 12))
            study.enqueue_trial(gains_to_params("bsmc", obj.default_gains))
            t0 = time.perf_counter()
            study.optimize(lambda t: obj(t), n_trials=n_trials, catch=(TrialFailed,))
            wall = time.perf_counter() - t0
            rows.append({"storage": label, "trials": n_trials, "wall [s]": wall, "trials/s": n_trials / wall})
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and trials (under a minute)")
    ap.add_argument("--repeat", type=int, default=None, help="repeats per timing (default 15, quick 5)")
    ap.add_argument("--trials", type=int, default=None, help="trials per tuning benchmark (default 200, quick 40)")
    ap.add_argument("--no-interpreted", action="store_true", help="skip the interpreted (no-JIT) baseline")
    a = ap.parse_args(argv)
    repeat = a.repeat or (5 if a.quick else 15)
    trials = a.trials or (40 if a.quick else 200)
    if repeat < 1 or trials < 1:
        raise ValueError("--repeat and --trials: expected at least 1")
    optuna.logging.set_verbosity(optuna.logging.ERROR)

    print("build times", file=sys.stderr)
    print(format_table(bench_build(repeat)))
    print("\nclosed-loop runs: 10 s, home start, default gains, no dense output", file=sys.stderr)
    runs = bench_runs(repeat, jit=True)
    if not a.no_interpreted:
        runs = pd.concat([runs, bench_runs(max(3, repeat // 3), jit=False)], ignore_index=True)
    print(format_table(runs))
    print(f"\ntuning throughput, {trials} trials, BSMC, scenario 2, TPE", file=sys.stderr)
    tun = bench_tuning(trials)
    print(format_table(tun))

    def med(c, s, jit=True):
        r = runs[(runs.controller == c) & (runs.scenario == s) & (runs.jit == jit)]
        return float(r["median [ms]"].iloc[0])

    print()
    print(f"build_bsmc_s: {float(runs[(runs.controller == 'bsmc') & runs.jit]['build [s]'].iloc[0]):.3f}")
    print(f"run_bsmc_s2_ms: {med('bsmc', 2):.2f}")
    if not a.no_interpreted:
        print(f"jit_speedup_bsmc_s2: {med('bsmc', 2, False) / med('bsmc', 2):.1f}")
    print(f"trials_per_s_default_storage: {float(tun['trials/s'].iloc[0]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
