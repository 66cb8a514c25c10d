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
    """Diagonal gains of the outer PD loop; the defaults are not in the paper.

    The defaults are critically damped, Kd = 2 sqrt(Kp), a double pole at -sqrt(Kp) per joint; how
    sqrt(Kp) = (64, 13, 13) 1/s was chosen is in docs/controllers.md, "Computed torque".

    Parameters
    ----------
    kp : tuple of 3 float, optional
        Proportional gain per joint, 1/s^2 (it acts inside Mbar).
    kd : tuple of 3 float, optional
        Derivative gain per joint, 1/s.

    Raises
    ------
    GainsError
        If a diagonal does not have 3 entries or an entry is not positive and finite.
    """

    diagonal: ClassVar[tuple[str, ...]] = ("kp", "kd")
    kp: tuple[float, float, float] = (4096.0, 169.0, 169.0)
    kd: tuple[float, float, float] = (128.0, 26.0, 26.0)


class CTC(Controller, register=True):
    """Computed torque (feedback linearisation with a PD outer loop) on the nominal model.

    Parameters
    ----------
    robot : DeltaRobot
        The controller's nominal model.
    reference : Reference
        The joint reference theta_d(t).
    """

    name = "ctc"
    gains_cls = CTCGains
    description = "computed torque (feedback linearisation with a PD outer loop)"
    label = "Computed torque"
    search_space = {"kp": (10.0, 1e5), "kd": (1.0, 1e3)}
    units = {"kp": "1/s^2", "kd": "1/s"}  # they act inside Mbar: v = theta_d'' - kd e1' - kp e1 in rad/s^2

    def torque(self, s, k):
        """Commanded torque Mbar (theta_d'' - Kd e1' - Kp e1) + Cbar theta' + gbar.

        Parameters
        ----------
        s : dict of str to casadi.SX
            The signals of `Controller.signals`.
        k : dict of str to casadi.SX
            The symbolic gains by name (`Gains.symbols`).

        Returns
        -------
        casadi.SX
            tau (3,), N m.
        """
        v = s["ddtheta_d"] - k["kd"] * s["de1"] - k["kp"] * s["e1"]
        return s["Mbar"] @ v + s["cbar"] + s["gbar"]
