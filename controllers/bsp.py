"""Backstepping: tau = Mbar (-e1 - c2 e2 + alpha1' - F), from V2 = V1 + e2^T e2 / 2."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from .base import Controller, Gains


@dataclass(frozen=True)
class BSPGains(Gains):
    diagonal: ClassVar[tuple[str, ...]] = ("c1", "c2")
    """Not in the paper: chosen so that scenario 1 converges in about 0.3 s on joint 1 and
    0.6 s on joints 2 and 3 (measured 0.31, 0.58, 0.66 s; README, "Default gains")."""

    c1: tuple[float, float, float] = (25.0, 10.0, 10.0)
    c2: tuple[float, float, float] = (25.0, 20.0, 20.0)


def backstepping_errors(s, c1):
    """alpha1 = -c1 e1 + theta_d', e2 = theta' - alpha1, alpha1' = -c1 e1' + theta_d'' (eqs. 28-30)."""
    alpha1 = -c1 * s["e1"] + s["dtheta_d"]
    e2 = s["dtheta"] - alpha1
    dalpha1 = -c1 * s["de1"] + s["ddtheta_d"]
    return e2, dalpha1


class Backstepping(Controller, register=True):
    name = "bsp"
    gains_cls = BSPGains
    description = "backstepping"
    label = "Backstepping"
    search_space = {"c1": (0.5, 200.0), "c2": (0.5, 200.0)}
    # inside Mbar, in rad/s^2: alpha1 = -c1 e1 + theta_d' [rad/s], c2 e2 with e2 [rad/s]
    units = {"c1": "1/s", "c2": "1/s"}

    def torque(self, s, k):
        e2, dalpha1 = backstepping_errors(s, k["c1"])
        return s["Mbar"] @ (-s["e1"] - k["c2"] * e2 + dalpha1 - s["F"])
