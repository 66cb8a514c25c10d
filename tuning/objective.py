"""The tuning objective: a pure function of the trial's gains.

`Objective.evaluate(gains)` scores one gain set over the study's scenarios with
cost-only runs (quadratures, no dense output); `Objective.replay(gains)` runs
the same loop with dense output for tables and plots. Each process builds its
own ClosedLoop on first use (integrators are not shared across threads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers import Gains, get_controller
from controllers.closed_loop import ClosedLoop, SimulationError
from controllers.results import SimResult
from model.dae import FORMULATIONS
from model.scenarios import Scenario, get_scenario

from .robust import aggregate, draws
from .space import suggest

COSTS = ("ise", "iae", "itae")
LIMIT_SLACK = 1e-4  # relative: the baseline's own peak must count as within its limit
BASELINE_DT = 1e-3  # s, dense grid (shared with replay) on which the baseline's peak torque is read (t = 0 included)


class TrialFailed(RuntimeError):
    """A trial that cannot be scored; the reason goes into its user attributes."""


@dataclass
class Evaluation:
    """Scores of one gain set. per_scenario: objective terms; constraint: per scenario,
    feasible when <= 0; cost and effort: the raw quadratures per scenario."""

    per_scenario: dict[int, float]
    cost: dict[int, float]
    effort: dict[int, float]
    constraint: dict[int, float]
    tau0: dict[int, list[float]]

    @property
    def value(self) -> float:
        return float(sum(self.per_scenario.values()))

    @property
    def feasible(self) -> bool:
        return all(c <= 0.0 for c in self.constraint.values())


@dataclass
class Objective:
    controller: str
    scenarios: tuple[int, ...]
    cost: str = "ise"
    effort_weight: float = 0.0
    trajectory: str = "figure8"
    start: str = "home"
    disturbance: str = "scenario"
    seed: int = 0
    max_torque: float | None = None  # N m, absolute limit; None: the baseline's peak per joint
    duration: float = 10.0  # s
    formulation: str = "ode"  # the reduced model with closed-form FK: same numbers to ~1e-6 rad, 2x faster
    drive: dict = field(default_factory=dict)  # Drive fields overriding every scenario's
    robust: int = 0  # K > 0: score each scenario over K random draws (tuning.robust), the same for every trial
    robust_cvar: float | None = None  # alpha: CVaR of the K draws instead of their mean
    robust_seed: int = 0
    _loop: ClosedLoop | None = field(default=None, init=False, repr=False)
    _baseline: dict[str, Any] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        get_controller(self.controller)
        if not self.scenarios:
            raise ValueError("--scenario: give at least one scenario")
        for s in self.scenarios:
            self.scenario(s)  # validates the drive overrides too
        if self.cost not in COSTS:
            raise ValueError(f"--cost: expected one of {', '.join(COSTS)}, got {self.cost!r}")
        if not (math.isfinite(self.effort_weight) and self.effort_weight >= 0):
            raise ValueError(f"--effort-weight: expected a number >= 0, got {self.effort_weight!r}")
        if self.robust < 0:
            raise ValueError(f"--robust: expected K >= 1 draws, got {self.robust}")
        if self.robust_cvar is not None and not (0.0 < self.robust_cvar < 1.0 and self.robust):
            raise ValueError(
                f"--robust-cvar: expected alpha in (0, 1) together with --robust K, got {self.robust_cvar}"
            )
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"--formulation: expected one of {', '.join(FORMULATIONS)}, got {self.formulation!r}")
        if self.max_torque is not None and not (math.isfinite(self.max_torque) and self.max_torque > 0):
            raise ValueError(f"--max-torque: expected a positive torque in N m, got {self.max_torque!r}")

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_loop"] = None  # each process builds its own integrators
        return state

    # ---------------------------------------------------------------- setup
    @property
    def loop(self) -> ClosedLoop:
        if self._loop is None:
            soft = {self.scenario(s).drive.soft_start for s in self.scenarios}
            if len(soft) > 1:
                raise ValueError("--scenario: the scenarios ask for different soft starts; tune them apart")
            self._loop = ClosedLoop(self.controller, trajectory=self.trajectory, formulation=self.formulation,
                                    soft_start=soft.pop())
        return self._loop

    def scenario(self, number: int) -> Scenario:
        return get_scenario(number, self.disturbance, seed=self.seed, **self.drive)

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
        """The default gains' peak |tau_cmd| per joint (t = 0 included; the largest over the robust
        draws) and effort (their mean), per scenario."""
        if self._baseline is None:
            peaks, efforts = {}, {}
            for s in self.scenarios:
                runs = [self.loop.run(self.default_gains, sc, self.start, self.duration, dt=BASELINE_DT)
                        for sc in self.scenario_draws(s)]
                peaks[s] = np.max([np.max(np.abs(r.tau_cmd), axis=0) for r in runs], axis=0).tolist()
                efforts[s] = float(np.mean([np.sum(r.effort) for r in runs]))
            self._baseline = {"peak": peaks, "effort": efforts}
            self.loop.integrator(self.duration)  # build the cost-only integrator now, not in trial 0
        return self._baseline

    def limit(self, scenario: int) -> np.ndarray:
        """N m per joint: the absolute --max-torque, or the baseline's peak (with LIMIT_SLACK)."""
        if self.max_torque is not None:
            return np.full(3, float(self.max_torque))
        return np.asarray(self.baseline()["peak"][scenario]) * (1.0 + LIMIT_SLACK)

    # ---------------------------------------------------------------- scoring
    def evaluate(self, gains: Gains) -> Evaluation:
        per, cost, eff, cons, tau0 = {}, {}, {}, {}, {}
        for s in self.scenarios:
            lim = self.limit(s)
            terms, cs, es, cons_s = [], [], [], []
            for sc in self.scenario_draws(s):
                try:
                    r = self.loop.run(gains, sc, self.start, self.duration, tau_limit=lim)
                except SimulationError as exc:
                    raise TrialFailed(str(exc)) from None
                c = r.cost(self.cost)
                e = float(np.sum(r.effort))
                if not (math.isfinite(c) and math.isfinite(e)):
                    raise TrialFailed(f"scenario {s}: non-finite cost ({c}) or effort ({e})")
                term = c
                if self.effort_weight > 0:
                    term += self.effort_weight * e / self.baseline()["effort"][s]
                terms.append(term)
                cs.append(c)
                es.append(e)
                # sqrt of the excess quadrature, (N m) s^0.5, plus any excess at t = 0 itself
                # (a quadrature of a non-negative integrand can come out at -1e-17)
                over0 = float(np.max(np.abs(r.tau0) - lim))
                cons_s.append(float(math.sqrt(max(float(np.sum(r.excess)), 0.0)) + max(over0, 0.0)))
            per[s] = aggregate(terms, self.robust_cvar)
            cost[s], eff[s] = aggregate(cs, self.robust_cvar), float(np.mean(es))
            cons[s] = max(cons_s)  # feasible only if every draw keeps the limit
            tau0[s] = [float(v) for v in r.tau0]
        return Evaluation(per, cost, eff, cons, tau0)

    def replay(self, gains: Gains, dt: float = 1e-3) -> dict[int, SimResult]:
        return {s: self.loop.run(gains, self.scenario(s), self.start, self.duration, dt=dt) for s in self.scenarios}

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
        return self.record(trial, ev, multi_objective)

    def record(self, trial: Any, ev: Evaluation, multi_objective: bool = False) -> float | list[float]:
        for s in self.scenarios:
            trial.set_constraint(f"torque_s{s}", ev.constraint[s])
            trial.set_user_attr(f"cost_s{s}", ev.cost[s])
            trial.set_user_attr(f"value_s{s}", ev.per_scenario[s])
            trial.set_user_attr(f"effort_s{s}", ev.effort[s])
        trial.set_user_attr("feasible", ev.feasible)
        if multi_objective:
            return [ev.per_scenario[s] for s in self.scenarios]
        return ev.value
