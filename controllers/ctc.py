"""Computed torque: tau = Mbar (theta_d'' - Kd e1' - Kp e1) + Cbar theta' + gbar.

On the controller's nominal model and from the measurements only, like every law: with an exact
model and no disturbance the closed loop is e1'' + Kd e1' + Kp e1 = 0, joint by joint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from .base import Controller, Gains


@dataclass(frozen=True)
class CTCGains(Gains):
    """Not in the paper. Critically damped, Kd = 2 sqrt(Kp): a double pole at -w per joint, with
    w = sqrt(Kp) = (64, 13, 13) 1/s. From home at rest in scenario 1 the error follows
    e(t) = (e0 + (e0' + w e0) t) exp(-w t) exactly, with e0 = (0.503, -0.367, -0.696) rad and
    e0' = -theta_d'(0) = (-0.190, 0.550, -0.758) rad/s. w was read off that formula for the paper's
    BSMC times (|e1| < 2 mrad to the end after about 0.1 s on joint 1, 0.6 s on joints 2 and 3):
    13 gives 0.555 and 0.626 s on joints 2 and 3; 0.1 s on joint 1 would need w = 77, but from
    w = 75 the scenario-4 run diverges (under the 30 N m saturation the coupling terms of Mbar v,
    sized for joint 1's -300 N m, drive joints 2 and 3 away while joint 1 cannot follow), so
    w = 64 (0.120 s; scenario 4 still runs with payloads up to 0.6 kg). The closed loop measures
    0.121, 0.555, 0.626 s, with tau_cmd(0) = (-241, 48, 60) N m."""

    diagonal: ClassVar[tuple[str, ...]] = ("kp", "kd")
    kp: tuple[float, float, float] = (4096.0, 169.0, 169.0)
    kd: tuple[float, float, float] = (128.0, 26.0, 26.0)


class CTC(Controller, register=True):
    name = "ctc"
    gains_cls = CTCGains
    description = "computed torque (feedback linearisation with a PD outer loop)"
    label = "Computed torque"
    search_space = {"kp": (10.0, 1e5), "kd": (1.0, 1e3)}
    units = {"kp": "1/s^2", "kd": "1/s"}  # they act inside Mbar: v = theta_d'' - kd e1' - kp e1 in rad/s^2

    def torque(self, s, k):
        v = s["ddtheta_d"] - k["kd"] * s["de1"] - k["kp"] * s["e1"]
        return s["Mbar"] @ v + s["cbar"] + s["gbar"]
