"""Backstepping sliding mode control, paper eq. (36) with sat(S2 / phi)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca

from .base import Controller, Gains
from .bsp import backstepping_errors


@dataclass(frozen=True)
class BSMCGains(Gains):
    """Paper gains (Sec. 4); phi is the boundary-layer width of sat (docs/controllers.md)."""

    diagonal: ClassVar[tuple[str, ...]] = ("mu", "eta", "c1", "c2")
    scalars: ClassVar[tuple[str, ...]] = ("phi",)
    mu: tuple[float, float, float] = (10.0, 4.0, 4.0)
    eta: tuple[float, float, float] = (850.0, 150.0, 150.0)
    c1: tuple[float, float, float] = (40.0, 5.0, 5.0)
    c2: tuple[float, float, float] = (5.0, 0.7, 0.7)
    phi: float = 1.0  # boundary layer of sat(S2 / phi)


def sat(x: ca.SX) -> ca.SX:
    return ca.fmin(ca.fmax(x, -1.0), 1.0)


def sliding_surface(s, k):
    e2, dalpha1 = backstepping_errors(s, k["c1"])
    return e2, dalpha1, k["mu"] * s["e1"] + e2


class BSMC(Controller, register=True):
    name = "bsmc"
    gains_cls = BSMCGains
    description = "backstepping sliding mode, paper eq. (36)"
    label = "BSMC (eq. 36)"
    # phi is not tuned; every range contains the paper's gains
    search_space = {"mu": (0.1, 100.0), "eta": (1.0, 5e3), "c1": (0.5, 200.0), "c2": (0.01, 50.0)}
    # rad/s^2 inside Mbar, with S2 and e2 in rad/s (docs/controllers.md, "Gains"). The cubic term
    # S2 (e1^T e2 + e2^T c2 e2) is not dimensionally consistent (its e1^T e2 part would need a hidden 1/rad^2);
    # s/rad^2 is the unit that makes the c2 part rad/s^2.
    units = {"mu": "1/s", "eta": "rad/s^2", "c1": "1/s", "c2": "s/rad^2", "phi": "rad/s"}

    def torque(self, s, k):
        e2, dalpha1, S2 = sliding_surface(s, k)
        cubic = S2 * (ca.dot(s["e1"], e2) + ca.dot(e2, k["c2"] * e2))
        return s["Mbar"] @ (-cubic - k["eta"] * sat(S2 / k["phi"]) + dalpha1 - k["mu"] * s["de1"] - s["F"])
