"""`python -m studies.bench`: build time, wall time per closed-loop run, tuning throughput.

Every figure is a median over repeated runs in this process, with the spread
(min-max). The last lines print the headline figures as `name: value`.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import optuna
import pandas as pd

from controllers import CONTROLLERS
from controllers.closed_loop import DEFAULT_OPTIONS, ClosedLoop
from model.dae import IntegratorOptions, jit_status
from model.errors import InputError
from model.scenarios import LoopSettings
from tuning.cli import ArgumentParser, run_cli
from tuning.objective import Objective, TrialFailed
from tuning.problem import Problem, add_problem_options, problem_from_args
from tuning.space import SPACES, gains_to_params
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


def bench_runs(repeat: int, jit: bool, formulations: tuple[str, ...]) -> pd.DataFrame:
    rows = []
    for form in formulations:
        for name in CONTROLLERS:
            t0 = time.perf_counter()
            opts = dataclasses.replace(DEFAULT_OPTIONS, jit=jit)
            loop = ClosedLoop(name, LoopSettings(formulation=form, options=opts))
            loop.integrator(10.0)
            build = time.perf_counter() - t0
            for s in (1, 2):
                loop.run(scenario=s)  # warm
                med, lo, hi = timed(lambda loop=loop, s=s: loop.run(scenario=s), repeat)
                rows.append({"formulation": form, "controller": name, "scenario": s, "jit": jit,
                             "build [s]": build, "median [ms]": 1e3 * med, "min [ms]": 1e3 * lo,
                             "max [ms]": 1e3 * hi})
    return pd.DataFrame(rows)


BASELINE_METHODS = ("BDF", "LSODA", "Radau", "RK45", "DOP853")  # DOP853 is the baseline's own default
BASELINE_RTOLS = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9)
EXPLICIT = ("RK45", "DOP853")
EXPLICIT_FOR = ("bsmc", 2)


def bench_baseline(repeat: int, controllers: tuple[str, ...], scenarios: tuple[int, ...],
                   methods: tuple[str, ...]) -> pd.DataFrame:
    """Workbench against the NumPy + solve_ivp baseline at matched accuracy.

    Accuracy: max |theta - theta_tight| on a 10 ms grid against the workbench at
    reltol 1e-10. For each method the baseline gets the loosest rtol whose error is
    no larger than the workbench's own at its default tolerances (the larger of the
    reduced-DAE and ODE runs). `ratio` is baseline / workbench ode (the tuning
    default); `ratio vs reduced` is baseline / workbench reduced DAE.
    """
    from studies.baselines.scipy_delta import NumpyDelta

    nd = NumpyDelta()
    rows = []
    for name in controllers:
        tight = ClosedLoop(name, LoopSettings(options=IntegratorOptions(reltol=1e-10, abstol=1e-12)))
        loops = {f: ClosedLoop(name, LoopSettings(formulation=f)) for f in ("reduced", "ode")}
        gains = tight.gains_cls().to_dict()
        for s in scenarios:
            ref = tight.run(scenario=s, dt=1e-2)
            wb = {}
            for f, loop in loops.items():
                err = float(np.max(np.abs(loop.run(scenario=s, dt=1e-2).theta - ref.theta)))
                loop.run(scenario=s)
                wb[f] = (err, timed(lambda loop=loop, s=s: loop.run(scenario=s), max(repeat, 5)))
            # the baseline must be as accurate as the less accurate of the two
            wb_err = max(e for e, _ in wb.values())
            for f, (err, t) in wb.items():
                rows.append({"controller": name, "scenario": s, "implementation": f"workbench {f}",
                             "rtol": loops[f].options.reltol, "max err [rad]": err,
                             "median [ms]": 1e3 * t[0], "min [ms]": 1e3 * t[1], "max [ms]": 1e3 * t[2],
                             "ratio": np.nan, "status": "ok"})
            wb_t = wb["ode"][1]
            for m in methods:
                if m in EXPLICIT and (name, s) != EXPLICIT_FOR:
                    continue  # 10-30 s a call: the explicit methods are measured on the headline pair only
                chosen = None
                for rt in BASELINE_RTOLS:
                    b = nd.simulate(name, gains, s, 10.0, t_eval=ref.t, method=m, rtol=rt, atol=rt * 1e-2)
                    err = float(np.max(np.abs(b.theta - ref.theta))) if b.status == 0 else np.inf
                    if err <= wb_err:
                        chosen = (rt, err)
                        break
                if chosen is None:  # listed, never dropped: it does not reach the workbench's accuracy
                    rows.append({"controller": name, "scenario": s, "implementation": f"scipy {m}",
                                 "rtol": BASELINE_RTOLS[-1], "max err [rad]": err, "median [ms]": np.nan,
                                 "min [ms]": np.nan, "max [ms]": np.nan, "ratio": np.nan,
                                 "ratio vs reduced": np.nan, "status": f"misses {wb_err:.2g} rad at every rtol"})
                    continue
                rt, err = chosen
                bt = timed(lambda m=m, rt=rt, s=s: nd.simulate(name, gains, s, 10.0, method=m, rtol=rt,
                                                               atol=rt * 1e-2), repeat)
                rows.append({"controller": name, "scenario": s, "implementation": f"scipy {m}", "rtol": rt,
                             "max err [rad]": err, "median [ms]": 1e3 * bt[0], "min [ms]": 1e3 * bt[1],
                             "max [ms]": 1e3 * bt[2], "ratio": bt[0] / wb_t[0], "status": "ok",
                             "ratio vs reduced": bt[0] / wb["reduced"][1][0]})
    return pd.DataFrame(rows)


def bench_scaling(repeat: int) -> pd.DataFrame:
    """BSMC, scenario 2: time against horizon and output density."""
    loop = ClosedLoop("bsmc")
    rows = []
    for T in (2.0, 10.0, 50.0):
        for dt in (None, 1e-3):
            loop.run(scenario=2, duration=T, dt=dt)
            med, lo, hi = timed(lambda T=T, dt=dt: loop.run(scenario=2, duration=T, dt=dt), repeat)
            rows.append({"horizon [s]": T, "output": "none" if dt is None else "1 kHz",
                         "median [ms]": 1e3 * med, "min [ms]": 1e3 * lo, "max [ms]": 1e3 * hi})
    return pd.DataFrame(rows)


def bench_workers(n_trials: int, pg_url: str | None, problem: Problem | None = None) -> pd.DataFrame:
    """The same study (default BSMC, scenario 2; the search's default sampler) with 1 and 2 worker processes, journal
    file and PostgreSQL; 1 worker is the command's own loop, with its --jobs helpers."""
    problem = problem or Problem()
    import contextlib
    import io
    import uuid

    from tuning.search import SearchConfig, run_search

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        urls = {"journal file (default)": f"journal:{Path(tmp) / 'w.log'}"}
        if pg_url:
            urls["postgresql"] = pg_url
        for label, url in urls.items():
            for workers in (1, 2):
                name = f"bench-w{workers}-{uuid.uuid4().hex[:6]}"
                t0 = time.perf_counter()
                cfg = SearchConfig(problem, trials=n_trials, workers=workers, seed=0, storage=url,
                                   study=name, export=str(Path(tmp) / f"{name}.yaml"), summary=False,
                                   progress=False)
                with contextlib.redirect_stderr(io.StringIO()):
                    rc = run_search(cfg, log=lambda _: None).returncode
                wall = time.perf_counter() - t0
                ts = optuna.load_study(study_name=name, storage=open_storage(url)).get_trials(deepcopy=False)
                span = (max(t.datetime_complete for t in ts if t.datetime_complete)
                        - min(t.datetime_start for t in ts if t.datetime_start)).total_seconds()
                rows.append({"storage": label, "workers": workers, "trials": n_trials, "rc": rc, "wall [s]": wall,
                             "trials/s": n_trials / wall, "trials/s, first to last trial": n_trials / span})
    df = pd.DataFrame(rows)
    df["status"] = ["ok" if rc == 0 else f"FAILED (rc {rc})" for rc in df["rc"]]
    ok = df["rc"] == 0  # a failed run yields no figure: its trials/s and every speedup against it are NaN
    for col in ("trials/s", "trials/s, first to last trial"):
        df.loc[~ok, col] = np.nan
    df["speedup"] = df["trials/s"] / df.groupby("storage")["trials/s"].transform("first")
    first = df.groupby("storage")["trials/s, first to last trial"].transform("first")
    df["speedup, first to last"] = df["trials/s, first to last trial"] / first
    return df


NOTEBOOK_CODE = """
import os
import time
from tuning import Problem, tune
p = Problem(controller="bsmc", scenarios=(2,))
tune(p, n_trials=2, jobs=1, verdict=False)  # the integrators built: the runs below are the tuning alone
for jobs in (1, 2):
    t0 = time.perf_counter()
    r = tune(p, n_trials={n}, seed=0, jobs=jobs, verdict=False)
    helpers = len([q for q in r.batch_pids if q != os.getpid()])  # processes beside this one that evaluated
    print("RESULT", jobs, {n} / (time.perf_counter() - t0), helpers, flush=True)
"""


def bench_notebook(n_trials: int, repeat: int = 2) -> pd.DataFrame | None:
    """tune(BSMC, scenario 2, n_trials) with jobs 1 and 2, in a script's process and in a Jupyter kernel (ipykernel
    through jupyter_client), the two interleaved `repeat` times; the helpers' start-up is in the time (a kernel
    starts its helper, a script forks it). None without jupyter_client and ipykernel (the `test` extra)."""
    try:
        import queue

        import jupyter_client
    except ImportError:
        return None
    code = NOTEBOOK_CODE.format(n=n_trials)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    rows = []

    def parse(text: str, where: str) -> None:
        for line in text.splitlines():
            if line.startswith("RESULT "):
                _, jobs, rate, procs = line.split()
                rows.append({"where": where, "jobs": int(jobs), "trials/s": float(rate), "helpers": int(procs)})

    with tempfile.TemporaryDirectory() as tmp:
        km = jupyter_client.KernelManager(kernel_name="python3")
        km.start_kernel(env=env, cwd=tmp, stderr=subprocess.DEVNULL)  # its own start-up notes
        kc = km.client()
        kc.start_channels()
        try:
            kc.wait_for_ready(timeout=120)
            for _ in range(repeat):
                r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp, env=env,
                                   timeout=1800)
                parse(r.stdout, "script")
                msg_id, text = kc.execute(code), ""
                while True:
                    try:
                        m = kc.get_iopub_msg(timeout=1800)
                    except queue.Empty:
                        break
                    if m["parent_header"].get("msg_id") != msg_id:
                        continue
                    if m["msg_type"] == "stream" and m["content"]["name"] == "stdout":
                        text += m["content"]["text"]
                    if m["msg_type"] == "status" and m["content"]["execution_state"] == "idle":
                        break
                parse(text, "kernel")
        finally:
            kc.stop_channels()
            km.shutdown_kernel(now=True)
    df = pd.DataFrame(rows)
    if df.empty:
        return df
    return (df.groupby(["where", "jobs"], sort=False)
            .agg(**{"trials/s (median)": ("trials/s", "median"), "min": ("trials/s", "min"),
                    "max": ("trials/s", "max"), "helpers": ("helpers", "max")}).reset_index())


def python_loop_sampled(loop: ClosedLoop, scenario, rate: float = 1000.0, duration: float = 10.0) -> float:
    """What the mapaccum replaces: one integrator call per sample from Python (10-s run, s)."""
    import casadi as ca

    from controllers.drive import applied, friction
    from controllers.layout import DRIVE_BLOCKS, ParamLayout
    from model.dae import ReducedODE, make_integrator
    from model.disturbances import N_PARAMS, disturbance

    plant = ReducedODE(loop.plant)
    t, x = ca.SX.sym("t"), ca.SX.sym("x", 6)
    one = ParamLayout((("t_k", 1), ("tau", 3), ("disturbance", N_PARAMS)) + DRIVE_BLOCKS)  # this integrator's p
    p1, sym = one.symbols()
    dv = one.pick(sym, DRIVE_BLOCKS)
    ode = plant.dae(x, ca.SX(0, 1), applied(sym["tau"], x[3:6], dv) - friction(x[3:6], dv),
                    disturbance(t + sym["t_k"], sym["disturbance"]), dv["phys"])[0]
    Ts = 1.0 / rate
    F = make_integrator("one_sample", {"t": t, "x": x, "z": ca.SX(0, 1), "p": p1, "ode": ode}, [Ts], loop.options)
    run = loop.layout.unpack(loop.parameters(loop.gains_cls(), scenario))
    k = run["gains"]
    fixed = {n: run[n] for n in one.names if n in run}
    x0 = np.concatenate(loop.start_pose("home"))
    t0 = time.perf_counter()
    xk, held = x0, np.zeros(3)
    for i in range(int(round(duration * rate))):
        now = np.asarray(loop.law.law(i * Ts, xk[:3], xk[3:], k)).ravel()
        xk = np.asarray(F(x0=xk, p=one.pack({"t_k": i * Ts, "tau": held, **fixed}))["xf"]).ravel()
        held = now  # one-sample delay, as in scenario 3
    return time.perf_counter() - t0


def bench_sampled(repeat: int, python_loop: bool) -> pd.DataFrame:
    from model.scenarios import get_scenario

    rows = []
    loop = ClosedLoop("bsmc", get_scenario(3).settings)  # scenarios 3 and 4 share the 1 kHz settings
    for sc in (3, 4):
        s = get_scenario(sc)
        loop.run(scenario=s)
        med, lo, hi = timed(lambda s=s: loop.run(scenario=s), repeat)
        rows.append({"what": f"scenario {sc}: 1 kHz, mapaccum, compiled", "median [ms]": 1e3 * med,
                     "min [ms]": 1e3 * lo, "max [ms]": 1e3 * hi})
    if python_loop:
        s = get_scenario(3)
        ts = [python_loop_sampled(loop, s) for _ in range(2)]
        rows.append({"what": "scenario 3: Python loop, one CVODES call per sample", "median [ms]": 1e3 * np.median(ts),
                     "min [ms]": 1e3 * min(ts), "max [ms]": 1e3 * max(ts)})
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
                loop = ClosedLoop("bsmc", LoopSettings(formulation=form, options=IntegratorOptions(jit=jit)))
                loop.integrator(10.0)
            n = 1 if jit else repeat
            label = f"bsmc closed loop + IDAS, {form}, jit={jit}"
            rows.append({"what": label, "median [ms]": 1e3 * timed(build, n)[0]})
    return pd.DataFrame(rows)


def bench_requirements(repeat: int) -> pd.DataFrame:
    """Per-trial cost of checking the requirements (#9) against the cost-only run a trial made before:
    BSMC, default gains, 10 s. `ratio` is against the cost-only run of the same scenario in this run."""
    from tuning.requirements import TUNER_BAND

    rows = []
    for s in (2, 3):
        obj = Objective("bsmc", (s,))
        sc = obj.scenario(s)
        loop = obj.loop(sc)  # the objective's own loop for all three, so that only the run differs
        obj.baseline()
        lim, g = obj.limit(s), loop.gains_cls()
        cases = {
            "cost only (a trial before requirements)": lambda sc=sc, lim=lim: loop.run(g, sc, tau_limit=lim),
            "tracked run (1 ms grid, convergence and RMS)": lambda sc=sc, lim=lim: loop.run(
                g, sc, tau_limit=lim, track=True, band=TUNER_BAND),
            "Objective.evaluate (tracked run + requirement checks)": lambda obj=obj: obj.evaluate(g),
        }
        base = None
        for label, fn in cases.items():
            fn()
            med, lo, hi = timed(fn, repeat)
            base = base or med
            rows.append({"scenario": s, "what": label, "median [ms]": 1e3 * med, "min [ms]": 1e3 * lo,
                         "max [ms]": 1e3 * hi, "ratio": med / base})
    return pd.DataFrame(rows)


def bench_tuning(n_trials: int, problem: Problem | None = None) -> pd.DataFrame:
    """Trials/s of a study (default BSMC, scenario 2; TPE) on three storages."""
    problem = problem or Problem()
    obj = problem.objective()
    obj.baseline()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        storages = {
            "journal file (default)": lambda: open_storage(f"journal:{Path(tmp) / 'j.log'}"),
            "in-memory": lambda: None,
            "sqlite": lambda: open_storage(f"sqlite:///{Path(tmp) / 't.db'}"),
        }
        for label, make in storages.items():
            study = optuna.create_study(storage=make(), sampler=make_sampler("tpe", 0, False,
                                                                             3 * len(SPACES[problem.controller])))
            study.enqueue_trial(gains_to_params(problem.controller, obj.default_gains))
            t0 = time.perf_counter()
            study.optimize(lambda t: obj(t), n_trials=n_trials, catch=(TrialFailed,))
            wall = time.perf_counter() - t0
            rows.append({"storage": label, "trials": n_trials, "wall [s]": wall, "trials/s": n_trials / wall})
    return pd.DataFrame(rows)


SEARCH_VARIANTS = {  # label -> run options: the default search, and the old default's sampler and loop
    "default (joints, --jobs 2)": {},
    "tpe, --jobs 1 (the default before)": {"sampler": "tpe", "jobs": 1},
}


def bench_scale(n_trials: int, problem: Problem | None = None, tail: int = 200, seed: int = 0) -> pd.DataFrame:
    """The whole search (run_search, journal file) of n_trials, default and the earlier default: trials/s over the
    run and over its last `tail` trials (trial completion times), and the best feasible value."""
    import contextlib
    import io

    from tuning.search import SearchConfig, run_search

    problem = problem or Problem()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, run in SEARCH_VARIANTS.items():
            name = f"scale-{len(rows)}"
            cfg = SearchConfig(problem, trials=n_trials, seed=seed, storage=f"journal:{Path(tmp) / f'{name}.log'}",
                               study=name, export=str(Path(tmp) / f"{name}.yaml"), summary=False, progress=False,
                               **run)
            t0 = time.perf_counter()
            with contextlib.redirect_stderr(io.StringIO()):
                res = run_search(cfg, log=lambda _: None)
            wall = time.perf_counter() - t0
            done = sorted(t.datetime_complete for t in res.study.get_trials(deepcopy=False) if t.datetime_complete)
            k = min(tail, len(done) - 1)
            span = (done[-1] - done[-1 - k]).total_seconds()
            rows.append({"search": label, "trials": n_trials, "seed": seed, "wall [s]": wall,
                         "trials/s": n_trials / wall, f"trials/s, last {k}": k / span if span > 0 else np.nan,
                         "best feasible": res.best.value if res.best is not None else np.nan})
    return pd.DataFrame(rows)


def bench_codegen(calls: int = 100_000) -> pd.DataFrame:
    """Each controller's law as generated C (studies.codegen, default gains): the time per call measured by a C
    loop of `calls` calls (no Python in the timing), its median and 99th percentile in us, the timer's own cost,
    and the median's share of a 1 ms sample period; one row per controller, with the cc flags."""
    from studies.codegen import find_compiler, timing_table

    if find_compiler() is None:
        return pd.DataFrame([{"controller": "-", "status": "no C compiler (cc or gcc): not measured"}])
    return pd.DataFrame(timing_table(calls))


SECTIONS = ("build", "runs", "sampled", "scaling", "baseline", "requirements", "tuning", "search", "scale",
            "workers", "codegen", "notebook")  # printed order


def parse_sections(text: str) -> tuple[str, ...]:
    """'requirements,tuning' -> the sections to run; 'all' -> every one."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    if names == ["all"]:
        return SECTIONS
    bad = [v for v in names if v not in SECTIONS]
    if bad or not names:
        raise InputError(f"--sections: {'unknown section ' + repr(bad[0]) if bad else 'no section named'} "
                         f"(expected a comma-separated list of {', '.join(SECTIONS)}, or all)")
    return tuple(v for v in SECTIONS if v in names)


def build_parser(problem_cls: type[Problem] = Problem) -> ArgumentParser:
    """The command's options; the Problem's fields come from tuning.problem (COMMANDS says which it sets itself)."""
    ap = ArgumentParser(prog="python -m studies.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="fewer repeats and trials (about two minutes; the scale section runs 300 trials, not 2000)")
    ap.add_argument("--repeat", type=int, default=None, help="repeats per timing (default 15, quick 5)")
    ap.add_argument("--trials", type=int, default=None, help="trials per tuning benchmark (default 200, quick 40)")
    ap.add_argument("--no-interpreted", action="store_true", help="skip the interpreted (no-JIT) baseline")
    ap.add_argument("--no-baseline", action="store_true", help="skip the SciPy baseline (needs the bench extra)")
    ap.add_argument("--postgres", default=os.environ.get("DELTA_TEST_POSTGRES"),
                    help="PostgreSQL URL for the worker benchmark (default $DELTA_TEST_POSTGRES; none: skipped)")
    ap.add_argument("--sections", default="all", metavar="LIST",
                    help=f"run only these, comma-separated: {', '.join(SECTIONS)} (default all); the headline "
                         "lines of the others are left out")
    add_problem_options(ap, problem_cls, command="studies.bench")  # what the tuning and workers sections tune
    return ap


def main(argv: list[str] | None = None, problem_cls: type[Problem] = Problem) -> int:
    ap = build_parser(problem_cls)
    a = ap.parse_args(argv)
    sections = parse_sections(a.sections)
    problem = problem_from_args(a, problem_cls)
    what = "BSMC, scenario 2" if problem == Problem() else f"problem {problem.study_name()}"
    for flag, v in (("--repeat", a.repeat), ("--trials", a.trials)):
        if v is not None and v < 1:  # 0 must not silently mean the default
            raise InputError(f"{flag}: expected at least 1, got {v}")
    repeat = a.repeat or (5 if a.quick else 15)
    trials = a.trials or (40 if a.quick else 200)
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    print(f"{jit_status()}; {os.cpu_count()} cores; {datetime.date.today().isoformat()}")

    runs = samp = base = req = tun = work = gen = search = scale = None
    if "build" in sections:
        print("build times", file=sys.stderr)
        print(format_table(bench_build(repeat), nan="-"))
    if "runs" in sections:
        print("\nclosed-loop runs: 10 s, home start, default gains, no dense output", file=sys.stderr)
        runs = bench_runs(repeat, True, ("reduced", "ode"))
        if not a.no_interpreted:
            runs = pd.concat([runs, bench_runs(max(3, repeat // 3), False, ("reduced",))], ignore_index=True)
        print(format_table(runs, nan="-"))
    if "sampled" in sections:
        print("\nsampled-data control: BSMC, 10 s at 1 kHz", file=sys.stderr)
        samp = bench_sampled(repeat, python_loop=not a.quick)
        print(format_table(samp, nan="-"))
    if "scaling" in sections:
        print("\nscaling: BSMC, scenario 2", file=sys.stderr)
        print(format_table(bench_scaling(repeat), nan="-"))
    if not a.no_baseline and "baseline" in sections:
        print("\nagainst the NumPy + scipy.integrate.solve_ivp baseline, matched accuracy", file=sys.stderr)
        if a.quick:
            base = bench_baseline(1, ("bsmc",), (2,), ("BDF",))
        else:
            base = bench_baseline(3, tuple(CONTROLLERS), (1, 2), BASELINE_METHODS)
        print(format_table(base, nan="-"))
    if "requirements" in sections:
        print("\nrequirements: per-trial cost against the cost-only run, BSMC, 10 s", file=sys.stderr)
        req = bench_requirements(repeat)
        print(format_table(req, nan="-"))
    if "tuning" in sections:
        print(f"\ntuning throughput, {trials} trials, {what}, TPE", file=sys.stderr)
        tun = bench_tuning(trials, problem)
        print(format_table(tun, nan="-"))
    if "search" in sections:
        print(f"\nthe search, {trials} trials, {what}, journal file: the default against the earlier default",
              file=sys.stderr)
        search = bench_scale(trials, problem, tail=trials // 2)
        print(format_table(search, nan="-"))
    if "scale" in sections:
        n = 300 if a.quick else 2000
        print(f"\nthe search at scale, {n} trials, {what}, journal file (minutes)", file=sys.stderr)
        scale = bench_scale(n, problem, tail=200 if not a.quick else 100)
        print(format_table(scale, nan="-"))
    if "workers" in sections:
        wt = 100 if a.quick else 400
        study_text = "BSMC study, scenario 2" if problem == Problem() else f"study {problem.study_name()}"
        print(f"\nparallel workers, {wt}-trial {study_text}, default sampler (whole command, worker start-up included)",
              file=sys.stderr)
        work = bench_workers(wt, None if a.quick else a.postgres, problem)  # PostgreSQL alone takes a minute
        print(format_table(work, nan="-"))

    if "codegen" in sections:
        print("\ncompiled law (studies.codegen, default gains): time per call, a C loop of 1e5 calls",
              file=sys.stderr)
        gen = bench_codegen()
        print(format_table(gen, nan="-"))
    note = None
    if "notebook" in sections:
        nt = 120 if a.quick else 480
        print(f"\na notebook against a script: tune, {nt} trials, BSMC, scenario 2, in memory", file=sys.stderr)
        note = bench_notebook(nt, 1 if a.quick else 3)
        if note is None:
            print("(skipped: needs jupyter_client and ipykernel, the test extra)")
        else:
            print(format_table(note, nan="-"))

    def med(c, s, jit=True, form="reduced"):
        r = runs[(runs.controller == c) & (runs.scenario == s) & (runs.jit == jit) & (runs.formulation == form)]
        return float(r["median [ms]"].iloc[0])

    print()
    if runs is not None:
        print(f"build_bsmc_s: {float(runs[(runs.controller == 'bsmc') & runs.jit]['build [s]'].iloc[0]):.3f}")
        print(f"run_bsmc_s2_ms_reduced: {med('bsmc', 2):.2f}")
        print(f"run_bsmc_s2_ms_ode: {med('bsmc', 2, form='ode'):.2f}")
        if not a.no_interpreted:
            print(f"jit_speedup_bsmc_s2: {med('bsmc', 2, False) / med('bsmc', 2):.1f}")
    if base is not None:
        sel = base[(base.controller == "bsmc") & (base.scenario == 2) & base.implementation.str.startswith("scipy")
                   & (base.status == "ok")]
        missed = base[base.status != "ok"]
        for _, r in missed.iterrows():
            print(f"baseline_misses_accuracy: {r['implementation']} ({r['controller']}, scenario {r['scenario']})")
        if len(sel):
            print(f"speedup_vs_scipy_bsmc_s2_ode: {float(sel['ratio'].min()):.0f}")
            print(f"speedup_vs_scipy_bsmc_s2_reduced: {float(sel['ratio vs reduced'].min()):.0f}")
    if samp is not None:
        print(f"sampled_1khz_10s_ms: {float(samp['median [ms]'].iloc[0]):.1f}")
        if len(samp) > 2:
            ms = samp["median [ms]"]
            print(f"mapaccum_speedup_vs_python_loop: {float(ms.iloc[2] / ms.iloc[0]):.1f}")
    if req is not None:
        for sc in (2, 3):
            r = req[(req.scenario == sc) & req.what.str.startswith("Objective")]
            print(f"requirements_cost_ratio_s{sc}: {float(r['ratio'].iloc[0]):.2f}")
    if tun is not None:
        print(f"trials_per_s_default_storage: {float(tun['trials/s'].iloc[0]):.1f}")
    for key, table in (("search", search), ("scale", scale)):
        if table is None:
            continue
        for i, tag in ((0, "default"), (1, "tpe_jobs1")):
            r = table.iloc[i]
            last = next(c for c in table.columns if c.startswith("trials/s, last"))
            n_last = last.rsplit(" ", 1)[1]
            print(f"{key}_{r['trials']}_{tag}_trials_per_s: {r['trials/s']:.1f}")
            print(f"{key}_{r['trials']}_{tag}_trials_per_s_last_{n_last}: {r[last]:.1f}")
            print(f"{key}_{r['trials']}_{tag}_best: {r['best feasible']:.6g}")
    storages = (("journal file (default)", "journal"), ("postgresql", "postgres"))
    for label, key in storages if work is not None else ():
        w = work[(work.storage == label) & (work.workers == 2)]
        if len(w) and not np.isfinite(w["speedup"].iloc[0]):
            print(f"two_worker_speedup_{key}: FAILED (see the table)")
        elif len(w):
            print(f"two_worker_speedup_{key}: {float(w['speedup'].iloc[0]):.2f}")
            print(f"two_worker_speedup_{key}_first_to_last_trial: {float(w['speedup, first to last'].iloc[0]):.2f}")
    if work is not None and (work.storage == "postgresql").any():
        for workers in (1, 2):
            j = work[(work.storage == "journal file (default)") & (work.workers == workers)]["trials/s"]
            pg = work[(work.storage == "postgresql") & (work.workers == workers)]["trials/s"]
            print(f"postgres_to_journal_trials_per_s_w{workers}: {float(pg.iloc[0] / j.iloc[0]):.2f}")
    if gen is not None and "median [us]" in gen:
        print(f"codegen_cc_flags: {gen['cc flags'].iloc[0]}")
        for _, r in gen.iterrows():
            key = r["controller"].replace("-", "_")
            print(f"codegen_{key}_us_per_call: {r['median [us]']:.3f}")
            print(f"codegen_{key}_share_of_1ms_pct: {r['share of 1 ms [%]']:.3f}")
    if note is not None and not note.empty:
        for jobs in (1, 2):
            k = note[(note["where"] == "kernel") & (note.jobs == jobs)]["trials/s (median)"]
            sc = note[(note["where"] == "script") & (note.jobs == jobs)]["trials/s (median)"]
            if len(k) and len(sc):
                print(f"kernel_to_script_trials_per_s_j{jobs}: {float(k.iloc[0] / sc.iloc[0]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
