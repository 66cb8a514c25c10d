"""Search spaces: one log-uniform range per diagonal gain entry, per controller.

Each controller's file states its ranges (`Controller.search_space`, the same range for the three
joints), and registering it checks that they contain its default gains (the paper's, for BSMC); the
scalar gains (the boundary width phi of the BSMC laws, the sign smoothing eps of STSMC) are not tuned.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

from optuna.distributions import FloatDistribution

from controllers import CONTROLLERS, Gains, get_controller


class _Spaces(Mapping[str, dict[str, tuple[float, float]]]):
    """controller name -> {gain: (low, high)}, read from the registered classes at each look-up, so a law
    registered later (a test's) is tunable too; an unknown name is a KeyError."""

    def __getitem__(self, name: str) -> dict[str, tuple[float, float]]:
        return dict(CONTROLLERS[name].search_space)

    def __iter__(self) -> Iterator[str]:
        return iter(CONTROLLERS)

    def __len__(self) -> int:
        return len(CONTROLLERS)

    def __repr__(self) -> str:
        return repr(dict(self))


SPACES: Mapping[str, dict[str, tuple[float, float]]] = _Spaces()


def param_name(gain: str, joint: int) -> str:
    return f"{gain}_{joint + 1}"


def distributions(controller: str) -> dict[str, FloatDistribution]:
    """Parameter name -> its Optuna distribution: what `suggest` asks each trial for."""
    return {param_name(g, j): FloatDistribution(lo, hi, log=True)
            for g, (lo, hi) in SPACES[controller].items() for j in range(3)}


def suggest(trial: Any, controller: str) -> Gains:
    """Draw one gain set from the trial (Optuna Trial, or FixedTrial / FrozenTrial to replay)."""
    kw = {
        g: tuple(trial.suggest_float(param_name(g, j), lo, hi, log=True) for j in range(3))
        for g, (lo, hi) in SPACES[controller].items()
    }
    return get_controller(controller).gains_cls(**kw)


def gains_to_params(controller: str, gains: Gains) -> dict[str, float]:
    return {param_name(g, j): float(getattr(gains, g)[j]) for g in SPACES[controller] for j in range(3)}


def params_to_gains(controller: str, params: dict[str, float]) -> Gains:
    kw = {g: tuple(float(params[param_name(g, j)]) for j in range(3)) for g in SPACES[controller]}
    return get_controller(controller).gains_cls(**kw)


def check_defaults_inside() -> None:
    """Every default gain lies in its range (a test calls this)."""
    for name, space in SPACES.items():
        d = get_controller(name).default_gains()
        for g, (lo, hi) in space.items():
            for v in getattr(d, g):
                if not lo <= v <= hi:
                    raise AssertionError(f"{name}.{g} default {v} outside [{lo}, {hi}]")
