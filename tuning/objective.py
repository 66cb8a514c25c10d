"""The tuning objective: a pure function of the trial's gains.

`Objective.evaluate(gains)` scores one gain set over the study's scenarios with
tracked cost runs (quadratures, plus the joint errors on the integrator's own 1 ms
grid; no dense output) and checks the requirements (tuning/requirements.py) in the
same runs; `Objective.replay(gains)` runs the same loop with dense output for tables
and plots. Each process builds its own ClosedLoop on first use (integrators are not
shared across threads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers import Gains, get_controller
from controllers.closed_loop import TRACK_DT, ClosedLoop, SimulationError, shared_loop
from controllers.results import SimResult, tracking
from model import DeltaParams
from model.dae import FORMULATIONS
from model.errors import InputError
from model.scenarios import LoopSettings, Scenario, get_scenario
from model.trajectories import DEFAULT_TRAJECTORY

from .jointwise import JOINT_VALUES
from .requirements import (
    MOTION,
    TUNER_BAND,
    TUNER_MARGIN,
    BaselineMetrics,
    Requirement,
    bounds,
    check_scenarios,
    tuner_bound,
    violation,
)
from .robust import aggregate, draws
from .space import suggest

COSTS = ("ise", "iae", "itae")
BASELINE_DT = 1e-3  # s, dense grid (shared with replay) on which the baseline's metrics are read (t = 0 included)


METRICS = "metrics"  # trial user attribute: {"s<N>": {cost, value, effort, conv, rms}} per scenario
SCENARIO_METRICS = ("cost", "value", "effort", "conv", "rms")


def scenario_metrics(t: Any, scenario: int) -> dict[str, Any]:
    """What a trial recorded for one scenario: cost, value and effort (the raw quadratures and the objective
    term), conv (s per joint, None: never) and rms (rad per joint), the worst over robust draws. Reads the
    one `metrics` attribute, or the `<metric>_s<N>` attributes a trial of an earlier version wrote; a metric
    the trial did not record is missing from the dict."""
    m = t.user_attrs.get(METRICS)
    if isinstance(m, dict) and isinstance(m.get(f"s{scenario}"), dict):
        return dict(m[f"s{scenario}"])
    return {k: t.user_attrs[f"{k}_s{scenario}"] for k in SCENARIO_METRICS if f"{k}_s{scenario}" in t.user_attrs}


class TrialFailed(RuntimeError):
    """A trial that cannot be scored; the reason goes into its user attributes."""


@dataclass
class Evaluation:
    """Scores of one gain set. per_scenario: objective terms; constraints: one per requirement
    (`s<N>_<metric>_<joint>`, relative violation, feasible when <= 0; the worst over robust draws);
    cost and effort: the raw quadratures per scenario; conv (s, None: never) and rms (rad) per
    scenario and joint, the worst over the draws, as the tuner read them."""

    per_scenario: dict[int, float]
    cost: dict[int, float]
    effort: dict[int, float]
    constraints: dict[str, float]
    tau0: dict[int, list[float]]
    conv: dict[int, list[float | None]] = field(default_factory=dict)
    rms: dict[int, list[float]] = field(default_factory=dict)
    joints: dict[int, list[float]] = field(default_factory=dict)  # per scenario: each joint's share of its term

    @property
    def joint_values(self) -> list[float]:
        """Each joint's share of `value` (summed over the scenarios): what the per-joint sampler learns from."""
        return [float(sum(v[j] for v in self.joints.values())) for j in range(3)] if self.joints else []

    @property
    def value(self) -> float:
        return float(sum(self.per_scenario.values()))

    @property
    def feasible(self) -> bool:
        return all(c <= 0.0 for c in self.constraints.values())


@dataclass
class Objective:
    controller: str
    scenarios: tuple[int, ...]
    cost: str = "ise"
    effort_weight: float = 0.0
    trajectory: str = DEFAULT_TRAJECTORY
    start: str = "home"
    disturbance: str = "scenario"
    seed: int = 0
    max_torque: float | None = None  # N m, absolute peak |tau_cmd| limit; replaces the peak requirement
    requirements: tuple[Requirement, ...] = ()  # what the user stated; the rest are the defaults
    disturbance_scale: float = 1.0  # amplitude factor of the disturbance
    duration: float = 10.0  # s
    formulation: str = "ode"  # the reduced model with closed-form FK: same numbers to ~1e-6 rad, 2x faster
    drive: dict = field(default_factory=dict)  # Drive fields overriding every scenario's
    robust: int = 0  # K > 0: score each scenario over K random draws (tuning.robust), the same for every trial
    robust_cvar: float | None = None  # alpha: CVaR of the K draws instead of their mean
    robust_seed: int = 0
    params: DeltaParams | None = None  # the plant (the paper's when None); the controller's model is the plant's
    nominal: DeltaParams | None = None  # the controller's model when it is not the plant (a replay on a true plant)
    _loops: dict[LoopSettings, ClosedLoop] = field(default_factory=dict, init=False, repr=False)
    _baseline: dict[str, Any] | None = field(default=None, init=False, repr=False)
    draws_completed: int = field(default=0, init=False, repr=False, compare=False)  # of the running evaluation

    def __post_init__(self) -> None:
        get_controller(self.controller)
        if not self.scenarios:
            raise InputError("scenarios: give at least one scenario", names=("scenarios",))
        if not (math.isfinite(self.disturbance_scale) and self.disturbance_scale >= 0):
            raise InputError(f"disturbance_scale: expected a finite number >= 0, got {self.disturbance_scale!r}",
                             names=("disturbance_scale",))
        for s in self.scenarios:  # validates the drive overrides, and the formulation against the sampling
            self.scenario(s).settings.replace(formulation=self.formulation, trajectory=self.trajectory)
        if self.cost not in COSTS:
            raise InputError(f"cost: expected one of {', '.join(COSTS)}, got {self.cost!r}", names=("cost",))
        if not (math.isfinite(self.effort_weight) and self.effort_weight >= 0):
            raise InputError(f"effort_weight: expected a number >= 0, got {self.effort_weight!r}",
                             names=("effort_weight",))
        if self.robust < 0:
            raise InputError(f"robust: expected K >= 1 draws, got {self.robust}", names=("robust",))
        if self.robust_cvar is not None and not (0.0 < self.robust_cvar < 1.0 and self.robust):
            raise InputError(f"robust_cvar: expected alpha in (0, 1) together with robust K, got {self.robust_cvar}",
                             names=("robust_cvar", "robust"))
        if self.formulation not in FORMULATIONS:
            raise InputError(f"formulation: expected one of {', '.join(FORMULATIONS)}, got {self.formulation!r}",
                             names=("formulation",))
        if self.max_torque is not None and not (math.isfinite(self.max_torque) and self.max_torque > 0):
            raise InputError(f"max_torque: expected a positive torque in N m, got {self.max_torque!r}",
                             names=("max_torque",))
        self.requirements = tuple(self.requirements)
        check_scenarios(list(self.requirements), self.scenarios)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_loops"] = {}  # each process builds its own integrators
        return state

    # ---------------------------------------------------------------- setup
    def loop_settings(self, sc: Scenario) -> LoopSettings:
        """The scenario's settings (sampling, soft start) with the study's formulation and trajectory."""
        return sc.settings.replace(formulation=self.formulation, trajectory=self.trajectory).resolved()

    def loop(self, sc: Scenario) -> ClosedLoop:
        """The loop for `loop_settings(sc)`: one per distinct settings, built on first use (or reused from this
        thread's earlier jobs)."""
        settings = self.loop_settings(sc)
        if settings not in self._loops:
            self._loops[settings] = shared_loop(self.controller, settings, self.params, self.nominal)
        return self._loops[settings]

    def prepare(self) -> None:
        """Build (or load from the JIT cache) every integrator the trials use, before the first trial."""
        for s in self.scenarios:
            for sc in self.scenario_draws(s):
                loop = self.loop(sc)
                if loop.settings.sampled:
                    loop.sampled(self.duration)
                else:
                    loop.integrator(self.duration, TRACK_DT)

    def scenario(self, number: int) -> Scenario:
        return get_scenario(number, self.disturbance, seed=self.seed, scale=self.disturbance_scale, **self.drive)

    def scenario_draws(self, number: int) -> list[Scenario]:
        """The scenario itself, or its K robust draws (common random numbers)."""
        sc = self.scenario(number)
        if not self.robust:
            return [sc]
        return [d.apply(sc) for d in draws(self.robust, self.robust_seed)]

    @property
    def default_gains(self) -> Gains:
        return get_controller(self.controller).default_gains()

    def baseline(self) -> dict[str, Any]:
        """Per scenario: what the default gains achieve in each robust draw (BaselineMetrics, from a
        1 ms replay, t = 0 included), their mean effort, and the requirement bounds per draw."""
        if self._baseline is None:
            metrics, efforts, bnds = {}, {}, {}
            for s in self.scenarios:
                runs = [(sc, self.loop(sc).run(self.default_gains, sc, self.start, self.duration, dt=BASELINE_DT))
                        for sc in self.scenario_draws(s)]
                metrics[s] = [BaselineMetrics.from_metrics(r.metrics(), tracking(r.t, r.err, TUNER_BAND)[0])
                              for _, r in runs]
                efforts[s] = float(np.mean([np.sum(r.effort) for _, r in runs]))
                bnds[s] = [bounds(m, s, list(self.requirements), sc.drive.tau_max, self.max_torque)
                           for m, (sc, _) in zip(metrics[s], runs, strict=True)]
            self._baseline = {"metrics": metrics, "effort": efforts, "bounds": bnds}
            self.prepare()  # now, not in trial 0
        return self._baseline

    def bounds(self, scenario: int) -> dict[str, np.ndarray]:
        """metric -> (3,) bound (NaN: none) in the scenario; over robust draws, the tightest."""
        per_draw = self.baseline()["bounds"][scenario]
        return {m: np.fmin.reduce([b[m] for b in per_draw]) if len(per_draw) > 1 else per_draw[0][m]
                for m in per_draw[0]}

    def limit(self, scenario: int) -> np.ndarray:
        """N m per joint: the peak |tau_cmd| bound (inf where there is none)."""
        return np.nan_to_num(self.bounds(scenario)["peak"], nan=np.inf)

    @property
    def needs_dense(self) -> bool:
        """A chatter or motion requirement needs tau or p on a grid: those trials run with dense output."""
        return any(np.isfinite(b[m]).any() for bs in self.baseline()["bounds"].values() for b in bs
                   for m in ("chatter", *MOTION))

    # ---------------------------------------------------------------- scoring
    def _check(self, r, bnd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Relative violation per metric and joint of one run (NaN: no requirement)."""
        lim = tuner_bound("peak", bnd["peak"])
        with np.errstate(invalid="ignore"):
            # sqrt of the excess quadrature, (N m) s^0.5, plus any excess at t = 0 itself (a quadrature of a
            # non-negative integrand can come out at -1e-17); 0 when met, so "met" reads as -margin
            over = np.sqrt(np.maximum(np.asarray(r.excess, float), 0.0)) + np.maximum(np.abs(r.tau0) - lim, 0.0)
            peak = np.where(over > 0, over / lim, -TUNER_MARGIN["peak"])
            out = {"peak": np.where(np.isfinite(bnd["peak"]), peak, np.nan),
                   "conv": violation("conv", r.convergence, bnd["conv"], self.duration),
                   "rms": violation("rms", r.rms_late, tuner_bound("rms", bnd["rms"]), self.duration, bnd["rms"])}
            if np.isfinite(bnd["chatter"]).any():
                out["chatter"] = violation("chatter", r.chatter, tuner_bound("chatter", bnd["chatter"]),
                                           self.duration, bnd["chatter"])
            for m in MOTION:  # read on the 1 ms grid of the dense run: no tuner margin beyond the grid's
                if np.isfinite(bnd[m]).any():
                    out[m] = violation(m, np.array([r.motion_worst[m]]), bnd[m], self.duration)
        return out

    def _run(self, gains: Gains, sc: Scenario, lim: np.ndarray, dense: bool):
        """A tracked cost run; with dense output when a metric needs it (chatter)."""
        lim = np.where(np.isfinite(lim), lim, np.inf)
        if not dense:
            return self.loop(sc).run(gains, sc, self.start, self.duration, tau_limit=lim, track=True,
                                     band=TUNER_BAND)
        r = self.loop(sc).run(gains, sc, self.start, self.duration, dt=BASELINE_DT, tau_limit=lim)
        m = r.metrics()
        conv, rms = tracking(r.t, r.err, TUNER_BAND)
        r.convergence, r.rms_late, r.chatter = conv, rms, m["chattering"].to_numpy()
        r.motion_worst = r.motion().worst()
        return r

    def evaluate(self, gains: Gains) -> Evaluation:
        per, cost, eff, tau0, cons, convs, rmss, joints = {}, {}, {}, {}, {}, {}, {}, {}
        dense = self.needs_dense
        self.draws_completed = 0  # runs finished so far in this evaluation (where an abort landed)
        for s in self.scenarios:
            terms, cs, es, shares = [], [], [], []
            worst: dict[str, np.ndarray] = {}
            conv_w, rms_w = np.zeros(3), np.zeros(3)
            for sc, bnd in zip(self.scenario_draws(s), self.baseline()["bounds"][s], strict=True):
                try:
                    r = self._run(gains, sc, tuner_bound("peak", bnd["peak"]), dense)
                except SimulationError as exc:
                    raise TrialFailed(str(exc)) from None
                self.draws_completed += 1
                c = r.cost(self.cost)
                e = float(np.sum(r.effort))
                if not (math.isfinite(c) and math.isfinite(e)):
                    raise TrialFailed(f"scenario {s}: non-finite cost ({c}) or effort ({e})")
                term = c
                share = np.asarray(getattr(r, self.cost), float).copy()
                if self.effort_weight > 0:
                    term += self.effort_weight * e / self.baseline()["effort"][s]
                    share += self.effort_weight * np.asarray(r.effort, float) / self.baseline()["effort"][s]
                terms.append(term)
                shares.append(share)
                cs.append(c)
                es.append(e)
                for metric, v in self._check(r, bnd).items():  # every draw must meet every requirement
                    worst[metric] = v if metric not in worst else np.fmax(worst[metric], v)
                conv_w = np.fmax(conv_w, np.where(np.isnan(r.convergence), np.inf, r.convergence))
                rms_w = np.fmax(rms_w, r.rms_late)
            per[s] = aggregate(terms, self.robust_cvar)
            joints[s] = [float(aggregate([sh[j] for sh in shares], self.robust_cvar)) for j in range(3)]
            cost[s], eff[s] = aggregate(cs, self.robust_cvar), float(np.mean(es))
            for metric, v in worst.items():
                if metric in MOTION:  # one value per scenario
                    if np.isfinite(v[0]):
                        cons[f"s{s}_{metric}"] = float(v[0])
                    continue
                for j in range(3):
                    if np.isfinite(v[j]):
                        cons[f"s{s}_{metric}_{j + 1}"] = float(v[j])
            convs[s] = [None if math.isinf(v) else float(v) for v in conv_w]
            rmss[s] = [float(v) for v in rms_w]
            tau0[s] = [float(v) for v in r.tau0]
        return Evaluation(per, cost, eff, cons, tau0, convs, rmss, joints)

    def replay(self, gains: Gains, dt: float = 1e-3) -> dict[int, SimResult]:
        out = {}
        for s in self.scenarios:
            sc = self.scenario(s)
            out[s] = self.loop(sc).run(gains, sc, self.start, self.duration, dt=dt)
        return out

    def __call__(self, trial: Any, multi_objective: bool = False, guard: Any = None) -> float | list[float]:
        """Score an Optuna trial. `guard`: a context manager around the simulations only
        (the search uses it to let a second Ctrl-C abort a simulation, never a storage write)."""
        gains = suggest(trial, self.controller)
        try:
            if guard is None:
                ev = self.evaluate(gains)
            else:
                with guard:
                    ev = self.evaluate(gains)
        except TrialFailed as exc:
            trial.set_user_attr("fail_reason", str(exc))
            raise
        except KeyboardInterrupt:  # aborted (a second Ctrl-C): record how far the trial got, outside the runs
            trial.set_user_attr("draws_completed", self.draws_completed)
            trial.set_user_attr("draws", self.n_draws)
            raise
        return self.record(trial, ev, multi_objective)

    @property
    def n_draws(self) -> int:
        """The runs one evaluation makes: one per scenario, or K per scenario with robust draws."""
        return len(self.scenarios) * max(1, self.robust)

    def record(self, trial: Any, ev: Evaluation, multi_objective: bool = False) -> float | list[float]:
        for key, v in ev.constraints.items():
            trial.set_constraint(key, v)
        constraints_list(trial, list(ev.constraints.values()))
        # one attribute for all scenarios: every attribute is a storage write (a transaction on PostgreSQL)
        trial.set_user_attr(METRICS, {f"s{s}": {"cost": ev.cost[s], "value": ev.per_scenario[s],
                                                "effort": ev.effort[s], "conv": ev.conv[s], "rms": ev.rms[s]}
                                      for s in self.scenarios})
        if not multi_objective:
            trial.set_user_attr(JOINT_VALUES, ev.joint_values)
        trial.set_user_attr("feasible", ev.feasible)
        if multi_objective:
            return [ev.per_scenario[s] for s in self.scenarios]
        return ev.value


def constraints_list(trial: Any, values: list[float]) -> None:
    """Also store the constraints as the list Optuna's samplers write (system attribute `constraints`),
    the only form optuna-dashboard 0.21 reads for a trial's feasibility. Optuna has no public call
    for a trial's system attributes; this is the one place that reaches past it."""
    storage, trial_id = getattr(trial, "storage", None), getattr(trial, "_trial_id", None)
    if storage is not None and trial_id is not None:
        storage.set_trial_system_attr(trial_id, "constraints", [float(v) for v in values])
