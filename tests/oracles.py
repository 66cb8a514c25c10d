"""Independent oracles for the tests: what a stored trial means, read from its raw constraint values by the
stated rule (feasible: every constraint <= 0), without the tool's own tuning.study helpers; and a law's
command at t = 0 from the hand-written NumPy model (studies/baselines/scipy_delta.py)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import optuna
from optuna.trial import TrialState

HOME = np.array([0.0, 0.0, -0.7])  # m, the start pose (docs/conventions.md)


def named(t: optuna.trial.FrozenTrial) -> dict[str, float]:
    """The trial's constraints by name (s2_rms_1, ...), without the unnamed list copy kept for the dashboard."""
    return {k: v for k, v in t.constraints.items() if not k.isdigit()}


def is_feasible(t: optuna.trial.FrozenTrial) -> bool:
    """Constrained (a trial with no named constraint is not) and every constraint met."""
    return bool(named(t)) and all(v <= 0.0 for v in named(t).values())


def complete(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


def best_feasible(trials: Iterable[optuna.trial.FrozenTrial]) -> optuna.trial.FrozenTrial | None:
    """The feasible complete trial with the least value (the earlier one on a tie); None if there is none."""
    ok = [t for t in trials if t.state == TrialState.COMPLETE and is_feasible(t)]
    return min(ok, key=lambda t: (t.value, t.number)) if ok else None


def numpy_tau0(name: str, gains: dict | None = None) -> np.ndarray:
    """The law's command at t = 0 from home at rest (its own states at zero), N m: the NumPy law on the NumPy
    model terms at the NumPy inverse kinematics of home. gains: the to_dict() form; default, the defaults."""
    from controllers import CONTROLLERS
    from studies.baselines.scipy_delta import NumpyDelta

    nd = NumpyDelta()
    th0 = nd.ik(HOME)
    mbar, cbar, gbar = nd.terms(th0, np.zeros(3))
    n = CONTROLLERS[name].n_state
    gd = CONTROLLERS[name].default_gains().to_dict() if gains is None else gains
    return nd.law(name, gd, 0.0, th0, np.zeros(3), mbar, cbar, gbar, np.zeros(n) if n else None)
