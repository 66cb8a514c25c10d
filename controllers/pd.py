"""Classical PD with optional gravity compensation: tau = -Kp e1 - Kd e1' + gbar."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca

from .base import Controller, Gains


@dataclass(frozen=True)
class PDGains(Gains):
    diagonal: ClassVar[tuple[str, ...]] = ("kp", "kd")
    scalars: ClassVar[tuple[str, ...]] = ()
    """Not in the paper: chosen so that scenario 1 converges in about 0.9 s on every joint
    (measured 0.91, 0.88, 0.98 s; README, "Default gains")."""

    kp: tuple[float, float, float] = (600.0, 600.0, 600.0)
    kd: tuple[float, float, float] = (100.0, 100.0, 100.0)


class PD(Controller, register=True):
    name = "pd"
    gains_cls = PDGains
    description = "classical PD with gravity compensation"
    label = "PD"
    search_space = {"kp": (10.0, 1e4), "kd": (1.0, 1e3)}
    units = {"kp": "N m/rad", "kd": "N m s/rad"}  # tau [N m] from e1 [rad] and e1' [rad/s] directly

    def __init__(self, robot, reference, gravity_compensation: bool = True) -> None:
        self.gravity_compensation = bool(gravity_compensation)
        super().__init__(robot, reference)

    def torque(self, s, k):
        tau = -k["kp"] * s["e1"] - k["kd"] * s["de1"]
        return tau + s["gbar"] if self.gravity_compensation else tau + ca.DM.zeros(3)
