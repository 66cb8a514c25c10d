"""`tuning.search --refine [N]`: a gradient-based local refinement of the search's best N feasible trials.

IPOPT (`casadi.nlpsol`, limited-memory Hessian) on the log gains within the search space (tuning/space.py),
with the requirements as smooth inequality constraints, computed on the ode plant at a tight tolerance with
forward AD through CVODES on the tracked run's own 1 ms grid:

- cost: the objective's own quadrature (ise / iae / itae summed over joints, plus the effort term);
- rms: the mean of e1^2 over the 1 ms samples t >= 1 s, exactly as the trial reads it, against the tuner's
  bound tightened by RMS_EXTRA;
- peak: tau_cmd(0)^2 against the tuner's limit tightened by PEAK_EXTRA, and the excess quadrature
  (integral of max(|tau_cmd| - limit, 0)^2, C1) over the run, normalised, at most EXCESS_TOL;
- conv: a smooth surrogate, the sum over the 1 ms samples from the bound on of max(|e1| - band', 0)^2
  (band' = the tuner's band less CONV_BAND_EXTRA), normalised, at most CONV_TOL; the convergence time
  itself is the objective's final check.

The point IPOPT returns is then recorded as a normal trial of the study: enqueued with its params and
evaluated by the search's own objective, so that the requirement check is the trial's own. If that trial is
infeasible or not better, the best point IPOPT visited that the smooth model finds feasible, then the points at
BACKTRACK of the step, are tried the same way (MAX_TRIALS trials at most); failing those, the search's best
stands.

A budget (`tuning.search --refine-time`, by default as long as the search's own trials took) bounds the whole
refinement, building the smooth model included (below MIN_BUDGET nothing is built): IPOPT's wall clock is set to
what is left of it, less one gradient and the candidates' trials, and the model refuses a run that would end past
it (NaN: IPOPT cuts that step, and its own clock then stops it).
docs/refine.md has the measurements.
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import optuna
from optuna.trial import TrialState

from controllers import get_controller
from controllers.closed_loop import TRACK_DT, ClosedLoop
from controllers.results import QUAD_NAMES, SETTLE_AFTER
from model.dae import IntegratorOptions, in_scratch
from model.errors import InputError
from model.interrupt import interruptible
from model.scenarios import get_scenario

from .objective import Objective
from .requirements import TIME_EPS, TUNER_BAND, tuner_bound
from .space import SPACES, param_name
from .study import feasible, trial_seconds

SMOOTH_SCENARIOS = (1, 2)  # 3 and 4 are sampled with a delay and saturated (4 also quantised, noisy): no gradient
# The gradient runs: tighter than the trials' 1e-6, so that IPOPT's line search sees a smooth cost; the AD agrees
# with a 1e-9 run's AD to ~1e-6 (measured on bsmc, scenario 2); forward mode over the 1 ms grid costs 1.0-1.5 s
# (20-30 value runs), and no less at a looser tolerance (measured).
OPTIONS = IntegratorOptions(reltol=1e-8, abstol=1e-10, max_num_steps=200_000)
MAX_ITER = 30  # IPOPT iterations per start
MAX_WALL = 120.0  # s, IPOPT's wall clock per start, whatever the budget
# IPOPT checks its wall clock only at the start of an iteration: its limit is the start's share less one gradient,
# and within the iteration in flight the model refuses a run that would end past the share (NaN: IPOPT cuts the
# step, then its own clock stops it)
ITERATION_GRADIENTS = 1.0
GRADIENT_VALUES = 2.0  # a gradient's cost in value runs per direction, until one is measured (20-30 for 12, measured)
# Below this budget the refinement is not even built: the smooth model takes 4-6 s to build and a gradient 1-1.5 s
# on this project's 2-core machine, so a shorter budget leaves no IPOPT iteration
MIN_BUDGET = 10.0  # s
TRUST = 0.5  # the step's bound in each log gain (a factor 1.65): a local refinement, and IPOPT's filter otherwise
# takes long steps deep into the squared-hinge forms (flat inside, steep outside) that 30 iterations do not undo
BACKTRACK = (0.5, 0.25)  # further fractions of the IPOPT step tried when its own point fails the trial's check
MAX_TRIALS = 3  # trials per start at most: IPOPT's point, then the best smooth-feasible one it visited or BACKTRACK
# Margins of the smooth forms on top of the tuner's own (requirements.TUNER_MARGIN): they cover the difference
# between the ode plant at 1e-8 and the trial's run at its own tolerance and formulation.
RMS_EXTRA = 2e-3  # relative, on the tuner's RMS bound
PEAK_EXTRA = 5e-4  # relative, on the tuner's peak limit (tau_cmd(0) and the excess quadrature)
CONV_BAND_EXTRA = 5e-6  # rad, on the tuner's 2 mrad band
# The squared-hinge forms are zero where met, so their bound is a small positive tolerance; the rows are divided
# by it (bound 1), so that IPOPT's absolute constraint tolerance is relative to it.
EXCESS_TOL = 1e-9  # the excess quadrature over (limit^2 x 1 ms): 1e-9 is 0.003 % over the limit held for 1 ms
CONV_TOL = 1e-6  # the band excess summed over the samples over band'^2: 1e-6 is one sample 0.1 % outside band'


class OutOfTime(RuntimeError):
    """The refinement's budget ran out before IPOPT could take a step."""


def check_refine(n: int, scenarios, multi_objective: bool, robust: int, drive: dict | None = None,
                 budget: float | None = None, timeout: float | None = None) -> None:
    """Everything the refinement needs, checked before anything is created; the InputError names the field
    (refine: n, refine_time: budget, timeout, multi_objective, robust, sample_rate)."""
    def bad(text: str, *names: str) -> InputError:
        return InputError(text, names=names)

    if n < 0:
        raise bad(f"refine: expected N >= 0 starting trials (0: off), got {n}", "refine")
    if budget is not None and not (math.isfinite(budget) and budget > 0):
        raise bad(f"refine_time: expected a positive number of seconds, got {budget!r}", "refine_time")
    if not n:
        if budget is not None:
            raise bad("refine_time: only with refine", "refine_time", "refine")
        return
    if timeout and budget is not None and budget >= timeout:
        raise bad(f"refine_time: expected less than timeout ({timeout:g} s), got {budget:g}", "refine_time",
                  "timeout")
    if multi_objective:
        raise bad("refine: not with multi_objective (the refinement minimises one value)", "refine",
                  "multi_objective")
    if robust:
        raise bad("refine: not with robust (the draws' worst case has no gradient)", "refine", "robust")
    unsmooth = [s for s in dict.fromkeys(scenarios) if s not in SMOOTH_SCENARIOS]
    if unsmooth:
        why = {3: "sampled with a delay and saturated", 4: "sampled, saturated, quantised and noisy"}.get(
            unsmooth[0], "not a smooth scenario")
        raise bad(f"refine: scenario {unsmooth[0]} is {why}: no useful gradient; use 1 or 2", "refine")
    for s in scenarios:
        sc = get_scenario(s, **(drive or {}))
        if sc.settings.sampled:
            raise bad(f"refine: scenario {s} is sampled here (sample_rate): no gradient", "refine", "sample_rate")


def _requested(stop) -> bool:
    """A Ctrl-C (GracefulStop) asked the refinement to stop; stop may be None."""
    return stop is not None and stop.requested


# --------------------------------------------------------------------------------------------- the smooth model
class _Model(ca.Callback):
    """y(x) and its Jacobian by forward AD, one integrator pass each, cached on x: IPOPT asks for f, g, their
    gradients separately, and CasADi would otherwise run the adjoint over the 10,000 output points."""

    def __init__(self, y: ca.Function, yj: ca.Function, stop=None, until: float = math.inf) -> None:
        ca.Callback.__init__(self)
        self._y, self._yj, self.stop = y, yj, stop
        self.until = until  # time.perf_counter(): no run that would end past it (NaN instead)
        self.timed_out = False
        self.t_y: float | None = None  # s, the last value run
        self.t_jac: float | None = None  # s, the last gradient run
        self.n, self.m = y.size1_in(0), y.size1_out(0)
        self._cache: dict[bytes, np.ndarray] = {}
        self._jcache: dict[bytes, np.ndarray] = {}
        self.calls = {"y": 0, "jac": 0}
        self._jac = None
        self.construct("refine_y", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.m, 1)

    def _nan(self, shape) -> np.ndarray:
        return np.full(shape, np.nan)

    def gradient_seconds(self) -> float:
        """What a gradient run takes: the last one measured, else GRADIENT_VALUES x n value runs."""
        if self.t_jac is not None:
            return self.t_jac
        return GRADIENT_VALUES * self.n * (self.t_y or 0.0)

    def _halted(self, need: float) -> bool:
        if time.perf_counter() + need > self.until:
            self.timed_out = True
            return True
        return _requested(self.stop)

    def values(self, x) -> np.ndarray:
        x = np.asarray(x, float).ravel()
        key = x.tobytes()
        if key not in self._cache:
            if self._halted(self.t_y or 0.0):
                return self._nan(self.m)
            self.calls["y"] += 1
            t0 = time.perf_counter()
            try:
                self._cache[key] = np.asarray(self._y(x), float).ravel()
            except RuntimeError:  # the integrator failed there: IPOPT cuts the step
                self._cache[key] = self._nan(self.m)
            self.t_y = time.perf_counter() - t0
        return self._cache[key]

    def jacobian(self, x) -> np.ndarray:
        x = np.asarray(x, float).ravel()
        key = x.tobytes()
        if key not in self._jcache:
            if self._halted(self.gradient_seconds()):
                return self._nan((self.m, self.n))
            self.calls["jac"] += 1
            t0 = time.perf_counter()
            try:
                y, J = self._yj(x)
                self._cache[key] = np.asarray(y, float).ravel()
                self._jcache[key] = np.asarray(J, float)
            except RuntimeError:
                self._jcache[key] = self._nan((self.m, self.n))
            self.t_jac = time.perf_counter() - t0
        return self._jcache[key]

    def eval(self, arg):
        return [ca.DM(self.values(arg[0]))]

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _Jacobian(self, name, opts)
        return self._jac


class _Jacobian(ca.Callback):
    def __init__(self, model: _Model, name: str, opts: dict) -> None:
        ca.Callback.__init__(self)
        self.model = model
        self.construct(name, opts)

    def get_n_in(self) -> int:
        return 2  # x, and the nominal output

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.model.n, 1) if i == 0 else ca.Sparsity.dense(self.model.m, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.model.m, self.model.n)

    def eval(self, arg):
        return [ca.DM(self.model.jacobian(arg[0]))]


@dataclass
class Row:
    """One smooth constraint: g = y[index] transformed, g <= upper."""

    name: str  # s2_rms_1, ...
    upper: float


@dataclass
class SmoothProblem:
    """The objective's cost and requirements as smooth functions of the log gains x (names: `names`).

    y(x) per scenario: [term, ms_1..3 (rad^2), band_1..3 (rad^2), excess_1..3 ((N m)^2 s), tau0_1..3 (N m)];
    `cost(x)` is the objective's value (the sum of the terms), `constraints(x)` the g <= upper rows (`rows`)."""

    obj: Objective
    options: IntegratorOptions = OPTIONS
    names: list[str] = field(init=False)
    lower: np.ndarray = field(init=False)
    upper: np.ndarray = field(init=False)
    rows: list[Row] = field(init=False)

    def __post_init__(self) -> None:
        # CasADi JIT-compiles the derivative integrators as the Jacobian is built, writing their C source into the
        # working folder: build in a scratch folder of the build's own, not the caller's
        in_scratch(self._build, prefix="delta-refine-")

    def _build(self) -> None:
        obj = self.obj
        check_refine(1, obj.scenarios, False, obj.robust, obj.drive)
        space = SPACES[obj.controller]
        gains_cls = get_controller(obj.controller).gains_cls
        self.names = [param_name(g, j) for g in space for j in range(3)]
        self.lo = np.array([space[g][0] for g in space for j in range(3)], float)  # the search space itself
        self.hi = np.array([space[g][1] for g in space for j in range(3)], float)
        self.lower, self.upper = np.log(self.lo), np.log(self.hi)
        index = [3 * gains_cls.diagonal.index(g) + j for g in space for j in range(3)]  # into Gains.vector()
        n = len(self.names)
        x = ca.MX.sym("x", n)
        ys, self.rows, self._scale = [], [], []
        duration = float(obj.duration)
        n_grid = int(round(duration / TRACK_DT))
        tgrid = np.linspace(0.0, duration, n_grid + 1)
        for s in obj.scenarios:
            sc = obj.scenario(s)
            loop = ClosedLoop(obj.controller, sc.settings.replace(formulation="ode", trajectory=obj.trajectory,
                                                                  options=self.options),
                              params=obj.params, nominal=obj.nominal)
            bnd = obj.bounds(s)
            lim = tuner_bound("peak", bnd["peak"]) * (1.0 - PEAK_EXTRA)  # NaN: no peak requirement
            base = obj.default_gains
            p_base = loop.parameters(base, sc, tau_limit=np.where(np.isfinite(lim), lim, np.inf))
            k_base = base.vector()[index]
            zeros = {name: np.zeros(size) for name, size in loop.layout.blocks}
            D = np.column_stack([loop.layout.pack({**zeros, "gains": np.eye(base.vector().size)[i]}) for i in index])
            p = ca.DM(p_base) + ca.mtimes(ca.DM(D), ca.exp(x) - ca.DM(k_base))
            x0, z0, _ = loop.initial_state(obj.start, p_base)  # the ode plant: the pose and xc(0), no gains
            out = loop.integrator(duration, TRACK_DT)(x0=x0, p=p)
            qf, xf = out["qf"][:, -1], out["xf"]
            i_cost, i_eff, i_ex = (QUAD_NAMES.index(q) for q in (obj.cost, "effort", "excess"))
            term = ca.sum1(qf[3 * i_cost : 3 * i_cost + 3])
            if obj.effort_weight > 0:
                term = term + obj.effort_weight * ca.sum1(qf[3 * i_eff : 3 * i_eff + 3]) / obj.baseline()["effort"][s]
            ref = np.asarray(loop.reference.joint.map(n_grid + 1)(tgrid)[0])
            e = ca.horzcat(ca.DM(x0[loop.form.i_theta]), xf[loop.form.i_theta, :]) - ca.DM(ref)
            late = (tgrid >= SETTLE_AFTER - 1e-12).astype(float)
            ms = ca.mtimes(e**2, ca.DM(late / late.sum()))  # the tracker's RMS^2: the mean over the samples
            band = TUNER_BAND - CONV_BAND_EXTRA
            conv = np.nan_to_num(bnd["conv"], nan=np.inf)
            # the trial's conv is t_{k+1} of the last sample k outside the band: conv <= bound wants every sample
            # from bound - 1 ms on inside
            windows = np.stack([(tgrid >= c - TRACK_DT - TIME_EPS).astype(float) for c in conv])
            outside = ca.fmax(ca.fabs(e) - band, 0.0) ** 2
            bandx = ca.vertcat(*[ca.mtimes(outside[j, :], ca.DM(windows[j])) for j in range(3)])
            tau0 = loop.outputs(0.0, x0, z0, p)[4]
            ys.append(ca.vertcat(term, ms, bandx, qf[3 * i_ex : 3 * i_ex + 3], tau0))
            rms = tuner_bound("rms", bnd["rms"]) * (1.0 - RMS_EXTRA)
            for j in range(3):  # (name, metric, scale, upper) in the order of y's blocks
                self._scale.append((s, j, rms[j], band, lim[j], conv[j]))
                if np.isfinite(rms[j]):
                    self.rows.append(Row(f"s{s}_rms_{j + 1}", 0.0))
                if np.isfinite(conv[j]):
                    self.rows.append(Row(f"s{s}_conv_{j + 1}", 1.0))
                if np.isfinite(lim[j]):
                    self.rows.append(Row(f"s{s}_peak0_{j + 1}", 0.0))
                    self.rows.append(Row(f"s{s}_excess_{j + 1}", 1.0))
        y = ca.vertcat(*ys)
        self.n, self.m = n, y.numel()
        self.y = ca.Function("refine_y", [x], [y])
        self.yj = ca.Function("refine_yj", [x], [y, ca.jtimes(y, x, ca.DM.eye(n))])  # forward mode, n directions

    def x_of(self, params: dict[str, float]) -> np.ndarray:
        return np.log([float(params[k]) for k in self.names])

    def params_of(self, x) -> dict[str, float]:
        """Trial params of a log-gain point, clipped into the search space's own bounds (exp(log(hi)) can round
        past hi, so the clip is on the stated ranges, not on their logs)."""
        return {k: float(np.clip(math.exp(v), a, b)) for k, v, a, b in zip(self.names, np.ravel(x), self.lo,
                                                                             self.hi, strict=True)}

    def _per_scenario(self, y):
        """Split y (any CasADi or numpy column) into the scenarios' blocks."""
        return [y[13 * i : 13 * i + 13] for i in range(len(self.obj.scenarios))]

    def cost(self, y):
        return sum(b[0] for b in self._per_scenario(y))

    def constraints(self, y):
        """The rows' g, in the order of `rows`."""
        out = []
        for i, b in enumerate(self._per_scenario(y)):
            for j in range(3):
                _, _, rms, band, lim, conv = self._scale[3 * i + j]
                if np.isfinite(rms):
                    out.append(b[1 + j] / rms**2 - 1.0)
                if np.isfinite(conv):
                    out.append(b[4 + j] / (band**2 * CONV_TOL))
                if np.isfinite(lim):
                    out.append((b[10 + j] / lim) ** 2 - 1.0)
                    out.append(b[7 + j] / (lim**2 * TRACK_DT * EXCESS_TOL))
        return out

    def evaluate(self, x) -> tuple[float, np.ndarray]:
        """The smooth model's cost and g - upper (feasible where every entry is <= 0) at x."""
        y = np.asarray(self.y(np.ravel(x)), float).ravel()
        g = np.array([float(v) for v in self.constraints(y)]) - np.array([r.upper for r in self.rows])
        return float(self.cost(y)), g


@dataclass
class IpoptResult:
    x: np.ndarray
    status: str
    iterations: int
    cost: float  # the smooth model's, at x
    violation: float  # the largest g - upper at x (<= 0: the smooth model finds x feasible)
    worst_row: str  # the row of that largest g - upper
    calls: dict
    wall: float
    visited: np.ndarray | None = None  # where x is infeasible in the smooth model: the best feasible point visited


def solve(problem: SmoothProblem, x_start: np.ndarray, stop=None, max_iter: int | None = None,
          max_wall: float | None = None, until: float = math.inf) -> IpoptResult:
    """IPOPT from x_start (log gains) on the smooth problem: its last iterate whatever the status, and where the
    smooth model finds that one infeasible, the lowest-cost feasible point it visited (if cheaper than the start).
    until: time.perf_counter() by which IPOPT is to be done (OutOfTime if not even one iteration fits)."""
    t0 = time.perf_counter()
    if t0 >= until:
        raise OutOfTime("none left when IPOPT was to start")
    model = _Model(problem.y, problem.yj, stop)
    x = ca.MX.sym("x", problem.n)
    y = model(x)
    x_start = np.clip(np.ravel(x_start), problem.lower, problem.upper)
    f0 = float(problem.cost(model.values(x_start)))
    if not (math.isfinite(f0) and f0 > 0):
        raise RuntimeError(f"the smooth model failed at the start (cost {f0})")
    wall = MAX_WALL if max_wall is None else max_wall
    if math.isfinite(until):
        t_grad = model.gradient_seconds()  # from the value run just made: no gradient spent on the check
        wall = min(wall, until - time.perf_counter() - ITERATION_GRADIENTS * t_grad)
        if wall <= 0:
            raise OutOfTime(f"a gradient takes about {t_grad:.1f} s, {max(until - time.perf_counter(), 0):.1f} s "
                            "left")
        model.until = until
    g = ca.vertcat(*problem.constraints(y))
    opts = {
        "print_time": False, "error_on_fail": False,
        "show_eval_warnings": False,  # the NaN of a refused or failed run is IPOPT's cue to cut the step
        "ipopt": {"hessian_approximation": "limited-memory", "print_level": 0, "sb": "yes",
                  "max_iter": int(MAX_ITER if max_iter is None else max_iter),
                  "max_wall_time": float(wall),
                  "tol": 1e-6, "constr_viol_tol": 1e-8, "acceptable_constr_viol_tol": 1e-6},
    }
    solver = ca.nlpsol("refine", "ipopt", {"x": x, "f": problem.cost(y) / f0, "g": g}, opts)
    lower, upper = np.fmax(problem.lower, x_start - TRUST), np.fmin(problem.upper, x_start + TRUST)
    ub = np.array([r.upper for r in problem.rows])
    # off the main thread, where CasADi cannot take a Ctrl-C for a failed callback; one cuts the solve short
    sol = interruptible(solver, x0=x_start, lbx=lower, ubx=upper, lbg=-np.inf, ubg=ub,
                        cancel=lambda: setattr(model, "until", -math.inf))
    stats = solver.stats()
    model.until = math.inf  # scoring the points below may take one more run
    status = str(stats.get("return_status", "?"))
    if model.timed_out:
        status = f"stopped at its time budget ({status})"
    x_last = np.clip(np.asarray(sol["x"], float).ravel(), lower, upper)

    def score(y):
        gv = np.array([float(v) for v in problem.constraints(y)]) - ub
        return float(problem.cost(y)), gv

    # IPOPT's last iterate at max_iter can sit outside a squared-hinge form it was still working back into: the
    # lowest-cost point it visited (iterates and line-search trials) that the smooth model finds feasible, and
    # cheaper than the start if that one is feasible too, is then a further candidate
    cost, gv = score(model.values(x_last))
    c_start, g_start = score(model.values(x_start))
    c_start = c_start if np.all(g_start <= 0) else math.inf  # from an infeasible start, any feasible point
    x_visited = None
    if not np.all(gv <= 0):
        visited = []
        for key, yv in model._cache.items():
            xv = np.frombuffer(key, dtype=float)
            c, g_v = score(yv)
            if np.all(g_v <= 0) and c < c_start and np.all(xv >= lower) and np.all(xv <= upper):
                visited.append((c, len(visited), xv))
        if visited:
            x_visited = np.array(min(visited, key=lambda v: v[:2])[2])
    worst = int(np.nanargmax(gv)) if gv.size and np.isfinite(gv).any() else None
    return IpoptResult(x_last, status, int(stats.get("iter_count", -1)),
                       cost, float(gv[worst]) if worst is not None else math.nan,
                       "" if worst is None else problem.rows[worst].name, dict(model.calls),
                       time.perf_counter() - t0, x_visited)


# -------------------------------------------------------------------------------------------- the refinement
@dataclass
class Outcome:
    """One start's refinement. trial: the refined trial that beat its start (None: the start stands)."""

    start: int
    start_value: float
    start_feasible: bool
    trial: int | None = None
    value: float | None = None
    tried: list[int] = field(default_factory=list)  # the trials it recorded, in order
    ipopt: IpoptResult | None = None
    wall: float = 0.0  # s, IPOPT and the trials
    step: str | None = None  # which candidate was kept: the IPOPT point, the best visited, a fraction of the step
    message: str = ""

    @property
    def improved(self) -> bool:
        return self.trial is not None


RunTrial = Callable[[dict, dict], "optuna.trial.FrozenTrial | None"]


def starting_trials(study: optuna.Study, n: int) -> list[optuna.trial.FrozenTrial]:
    """The best n feasible complete trials, by value, one per distinct gain set."""
    done = sorted((t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if feasible(t)),
                  key=lambda t: (sum(t.values), t.number))
    out, seen = [], set()
    for t in done:
        key = tuple(sorted(t.params.items()))
        if key not in seen:
            seen.add(key)
            out.append(t)
        if len(out) == n:
            break
    return out


def _better(t: optuna.trial.FrozenTrial | None, start: optuna.trial.FrozenTrial) -> bool:
    if t is None or t.state != TrialState.COMPLETE or not feasible(t):
        return False
    return not feasible(start) or sum(t.values) < sum(start.values)


def _why(t: optuna.trial.FrozenTrial | None, start: optuna.trial.FrozenTrial) -> str:
    if t is None:
        return "no trial recorded"
    if t.state != TrialState.COMPLETE:
        return f"trial {t.number} {t.state.name.lower()}" + (f" ({t.user_attrs['fail_reason']})"
                                                              if t.user_attrs.get("fail_reason") else "")
    if not feasible(t):
        worst = max((k for k in t.constraints if not k.isdigit()), key=lambda k: t.constraints[k])
        return f"trial {t.number} infeasible ({worst} {t.constraints[worst]:+.3g})"
    return f"trial {t.number} {sum(t.values):.5g} not better"


def refine_from(problem: SmoothProblem, start: optuna.trial.FrozenTrial, run_trial: RunTrial,
                log: Callable[[str], None] = print, stop=None, note: str = "",
                stands: str = "the search's best stands", until: float = math.inf,
                limit: str = "refine_time") -> Outcome:
    """Refine one trial: IPOPT on the smooth problem, then the trial's own evaluation of its point (and of the
    further candidates when that one fails: the best smooth-feasible point visited, BACKTRACK fractions).
    until: time.perf_counter() by which this start is to be done; IPOPT stops early enough for the trials of
    its candidates (each about as long as the start's own trial)."""
    t0 = time.perf_counter()
    v0, ok0 = float(sum(start.values)), feasible(start)
    out = Outcome(start.number, v0, ok0)
    within = "" if not math.isfinite(until) else f" within {max(until - t0, 0.0):.1f} s"
    log(f"refine from trial {start.number} ({v0:.5g}{'' if ok0 else ', infeasible'}): IPOPT on {problem.n} log "
        f"gains, {len(problem.rows)} smooth constraints, at most {MAX_ITER} iterations{within}{note}")
    x_start = problem.x_of(start.params)
    reserve = MAX_TRIALS * trial_seconds(start)  # the candidates' trials after IPOPT
    try:
        res = solve(problem, x_start, stop, until=until - reserve)
    except RuntimeError as exc:  # OutOfTime too
        out.wall = time.perf_counter() - t0
        why = (f"no time for an IPOPT iteration in its budget ({exc}; {limit})" if isinstance(exc, OutOfTime)
               else f"IPOPT failed ({str(exc).strip().splitlines()[-1]})")
        out.message = f"refine from trial {start.number}: {why}; {stands}"
        log(out.message)
        return out
    out.ipopt = res
    how = (f"IPOPT {res.status}, {res.iterations} iterations, {res.calls['jac']} gradients, {res.wall:.1f} s; "
           "smooth model " + ("feasible" if res.violation <= 0 else f"over a bound by {res.violation:.2g} "
                              f"({res.worst_row}, in units of its tolerance or bound)"))
    x_start = np.clip(x_start, problem.lower, problem.upper)
    step = res.x - x_start
    if not np.any(np.abs(step) > 1e-12) or _requested(stop):
        out.wall = time.perf_counter() - t0
        why = "interrupted" if _requested(stop) else "IPOPT did not move"
        out.message = f"refine from trial {start.number}: {why} ({how}); {stands}"
        log(out.message)
        return out
    tag = uuid.uuid4().hex[:8]
    reasons = []
    # IPOPT's point; then the best smooth-feasible point it visited, if its point is not; then BACKTRACK fractions of
    # its step: at most MAX_TRIALS trials in all
    candidates = [("the IPOPT point", 1.0, res.x)]
    if res.visited is not None:
        candidates.append(("the best smooth-feasible point IPOPT visited", "visited", res.visited))
    candidates += [(f"{frac:g} of the step", frac, x_start + frac * step) for frac in BACKTRACK]
    for k, (what, frac, x) in enumerate(candidates[:MAX_TRIALS]):
        if _requested(stop):
            reasons.append("interrupted")
            break
        if k and time.perf_counter() + trial_seconds(start) > until:  # IPOPT's own point is always tried
            reasons.append("out of time for further candidates")
            break
        attrs = {"refined_from": int(start.number), "source": "refine", "refine_step": frac, "refine_id": tag}
        t = run_trial(problem.params_of(x), attrs)
        if t is not None:
            out.tried.append(t.number)
        if _better(t, start):
            out.trial, out.value, out.step = t.number, float(sum(t.values)), what
            break
        reasons.append(_why(t, start) + ("" if frac == 1.0 else f" at {what}"))
    out.wall = time.perf_counter() - t0
    if out.improved:
        gain = (f"{100.0 * (v0 - out.value) / v0:.3g} % better" if ok0 else "feasible now")
        at = "" if not reasons else f", at {out.step} after {'; '.join(reasons)}"
        out.message = (f"refine: trial {start.number} -> trial {out.trial}: {out.value:.5g} ({gain}{at}; {how}; "
                       f"{out.wall:.1f} s in all)")
    else:
        ended = "infeasible" if not res.violation <= 0 else "feasible in the smooth model"
        out.message = (f"refine from trial {start.number}: IPOPT ended {ended}, the trial's check says "
                       f"{'; '.join(reasons)} ({how}; {out.wall:.1f} s in all); {stands}")
    log(out.message)
    return out


def refine(obj: Objective, study: optuna.Study, n: int, run_trial: RunTrial, log: Callable[[str], None] = print,
           stop=None, starts: list[optuna.trial.FrozenTrial] | None = None,
           problem: SmoothProblem | None = None, budget: float | None = None,
           limit: str = "refine_time") -> list[Outcome]:
    """Refine the best n feasible trials of the study (or `starts`); run_trial(params, user_attrs) enqueues the
    params and runs the search's own objective on them, returning the finished trial.
    budget: the refinement's wall time in s, building the smooth model included (None: no limit but MAX_WALL
    per start); what is left after the build is shared equally by the starts still to come. Below MIN_BUDGET
    nothing is built. limit: the flag that set the budget, named when it is too short."""
    t_begin = time.perf_counter()
    deadline = math.inf if budget is None else t_begin + budget
    starts = starting_trials(study, n) if starts is None else starts
    if not starts:
        log("refine: no feasible trial to start from; the search's result stands")
        return []
    if problem is None and budget is not None and budget < MIN_BUDGET:
        log(f"refine: the budget of {budget:.1f} s is below the {MIN_BUDGET:g} s that building the smooth model "
            f"and one IPOPT iteration take; nothing refined, the search's best stands ({limit})")
        return []
    note = ""
    if problem is None:
        problem = SmoothProblem(obj)
        note = f" (smooth model built in {time.perf_counter() - t_begin:.1f} s"
        note += ")" if budget is None else f" of the budget of {budget:.1f} s)"
    outcomes = []
    for i, t in enumerate(starts):
        if _requested(stop):
            break
        stands = "the search's best stands" if i == 0 else f"trial {t.number} stands"
        now = time.perf_counter()
        until = now + (deadline - now) / (len(starts) - i)
        outcomes.append(refine_from(problem, t, run_trial, log, stop, note if i == 0 else "", stands, until, limit))
    return outcomes


def trial_runner(study: optuna.Study, storage, spec, stop, on_done: Callable[[], None] = lambda: None) -> RunTrial:
    """run_trial for `refine`: enqueue, then one trial through the search's own loop (workers.run_trials: the
    same objective, heartbeat and failure handling as every other trial), found again by its refine_id."""
    from .workers import run_trials

    def run_trial(params: dict, attrs: dict) -> optuna.trial.FrozenTrial | None:
        study.enqueue_trial(params, user_attrs=attrs)
        left = [1]

        def claim() -> bool:
            if left[0] <= 0:
                return False
            left[0] -= 1
            return True

        run_trials(study, storage, spec, claim, stop, on_done)
        mine = [t for t in study.get_trials(deepcopy=False) if t.user_attrs.get("refine_id") == attrs["refine_id"]
                and t.user_attrs.get("refine_step") == attrs["refine_step"]]
        return mine[-1] if mine else None

    return run_trial


def refine_search(study: optuna.Study, storage, spec, stop, n: int, log: Callable[[str], None] = print,
                  budget: float | None = None, limit: str = "refine_time") -> list[Outcome]:
    """What `tuning.search --refine N` runs after the search loop and before the export, within `budget` s. A
    failure of the refinement itself (building the smooth model, IPOPT) is reported and leaves the search's
    result to export."""
    try:
        return refine(spec.objective, study, n, trial_runner(study, storage, spec, stop), log, stop, budget=budget,
                      limit=limit)
    except (RuntimeError, ArithmeticError) as exc:  # SimulationError is a RuntimeError too
        log(f"refine failed ({str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__}); "
            "the search's best stands")
        return []
