"""Backstepping: tau = Mbar (-e1 - c2 e2 + alpha1' - F), from V2 = V1 + e2^T e2 / 2."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from .base import Controller, Gains


@dataclass(frozen=True)
class BSPGains(Gains):
    """Diagonal backstepping gains; the defaults are not in the paper (docs/controllers.md, "Gains").

    Parameters
    ----------
    c1 : tuple of 3 float, optional
        Gain of the virtual velocity alpha1 = -c1 e1 + theta_d' per joint, 1/s.
    c2 : tuple of 3 float, optional
        Gain on the velocity error e2 per joint, 1/s.

    Raises
    ------
    GainsError
        If a diagonal does not have 3 entries or an entry is not positive and finite.
    """

    diagonal: ClassVar[tuple[str, ...]] = ("c1", "c2")

    c1: tuple[float, float, float] = (25.0, 10.0, 10.0)
    c2: tuple[float, float, float] = (25.0, 20.0, 20.0)


def backstepping_errors(s, c1):
    """The velocity error and the derivative of the virtual velocity (paper eqs. 28-30).

    alpha1 = -c1 e1 + theta_d', e2 = theta' - alpha1, alpha1' = -c1 e1' + theta_d''.

    Parameters
    ----------
    s : dict of str to casadi.SX
        The signals of `Controller.signals` (e1, de1, dtheta, dtheta_d, ddtheta_d).
    c1 : casadi.SX
        The diagonal of c1 (3,), 1/s.

    Returns
    -------
    e2 : casadi.SX
        (3,), rad/s.
    dalpha1 : casadi.SX
        alpha1' (3,), rad/s^2.
    """
    alpha1 = -c1 * s["e1"] + s["dtheta_d"]
    e2 = s["dtheta"] - alpha1
    dalpha1 = -c1 * s["de1"] + s["ddtheta_d"]
    return e2, dalpha1


class Backstepping(Controller, register=True):
    """Backstepping law on the nominal model (docs/controllers.md, "Backstepping").

    Parameters
    ----------
    robot : DeltaRobot
        The controller's nominal model.
    reference : Reference
        The joint reference theta_d(t).
    """

    name = "bsp"
    gains_cls = BSPGains
    description = "backstepping"
    label = "Backstepping"
    search_space = {"c1": (0.5, 200.0), "c2": (0.5, 200.0)}
    # inside Mbar, in rad/s^2: alpha1 = -c1 e1 + theta_d' [rad/s], c2 e2 with e2 [rad/s]
    units = {"c1": "1/s", "c2": "1/s"}

    def torque(self, s, k):
        """Commanded torque Mbar (-e1 - c2 e2 + alpha1' - F).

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
        e2, dalpha1 = backstepping_errors(s, k["c1"])
        return s["Mbar"] @ (-s["e1"] - k["c2"] * e2 + dalpha1 - s["F"])
