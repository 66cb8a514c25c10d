"""Classical PD with optional gravity compensation: tau = -Kp e1 - Kd e1' + gbar."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca

from .base import Controller, Gains


@dataclass(frozen=True)
class PDGains(Gains):
    """Diagonal PD gains; the defaults are not in the paper (docs/controllers.md, "Gains").

    Parameters
    ----------
    kp : tuple of 3 float, optional
        Proportional gain per joint, N m/rad.
    kd : tuple of 3 float, optional
        Derivative gain per joint, N m s/rad.

    Raises
    ------
    GainsError
        If a diagonal does not have 3 entries or an entry is not positive and finite.
    """

    diagonal: ClassVar[tuple[str, ...]] = ("kp", "kd")
    scalars: ClassVar[tuple[str, ...]] = ()

    kp: tuple[float, float, float] = (600.0, 600.0, 600.0)
    kd: tuple[float, float, float] = (100.0, 100.0, 100.0)


class PD(Controller, register=True):
    """Classical PD law on the joint error, with gravity compensation from the nominal model.

    Parameters
    ----------
    robot : DeltaRobot
        The controller's nominal model.
    reference : Reference
        The joint reference theta_d(t).
    gravity_compensation : bool, optional
        Add gbar(theta) to the PD torque (default True).
    """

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
        """Commanded torque -Kp e1 - Kd e1' (+ gbar).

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
        tau = -k["kp"] * s["e1"] - k["kd"] * s["de1"]
        return tau + s["gbar"] if self.gravity_compensation else tau + ca.DM.zeros(3)
