"""Backstepping sliding mode control, paper eq. (36) with sat(S2 / phi)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca

from .base import Controller, Gains
from .bsp import backstepping_errors


@dataclass(frozen=True)
class BSMCGains(Gains):
    """The paper's gains (its Sec. 4), shared by `BSMC` and `BSMCLyap`; units as the law's `units`.

    Parameters
    ----------
    mu : tuple of 3 float, optional
        Weight of e1 in the sliding surface S2 = mu e1 + e2, 1/s.
    eta : tuple of 3 float, optional
        Switching gain, rad/s^2.
    c1 : tuple of 3 float, optional
        Gain of the virtual velocity alpha1 = -c1 e1 + theta_d', 1/s.
    c2 : tuple of 3 float, optional
        Gain of the cubic term, s/rad^2 in eq. (36) (1/s in `BSMCLyap`).
    phi : float, optional
        Boundary-layer width of sat(S2 / phi), rad/s; not in the paper, not tuned.

    Raises
    ------
    GainsError
        If a diagonal does not have 3 entries or an entry is not positive and finite.
    """

    diagonal: ClassVar[tuple[str, ...]] = ("mu", "eta", "c1", "c2")
    scalars: ClassVar[tuple[str, ...]] = ("phi",)
    mu: tuple[float, float, float] = (10.0, 4.0, 4.0)
    eta: tuple[float, float, float] = (850.0, 150.0, 150.0)
    c1: tuple[float, float, float] = (40.0, 5.0, 5.0)
    c2: tuple[float, float, float] = (5.0, 0.7, 0.7)
    phi: float = 1.0  # boundary layer of sat(S2 / phi)


def sat(x: ca.SX) -> ca.SX:
    """Elementwise saturation clip(x, -1, 1).

    Parameters
    ----------
    x : casadi.SX
        Any shape, dimensionless.

    Returns
    -------
    casadi.SX
        The same shape, in [-1, 1].
    """
    return ca.fmin(ca.fmax(x, -1.0), 1.0)


def sliding_surface(s, k):
    """The backstepping errors and the sliding surface S2 = mu e1 + e2 (paper eq. 31).

    Parameters
    ----------
    s : dict of str to casadi.SX
        The signals of `Controller.signals`.
    k : dict of str to casadi.SX
        The symbolic gains of `BSMCGains` by name (c1 and mu are read).

    Returns
    -------
    e2 : casadi.SX
        (3,), rad/s.
    dalpha1 : casadi.SX
        alpha1' (3,), rad/s^2.
    S2 : casadi.SX
        (3,), rad/s.
    """
    e2, dalpha1 = backstepping_errors(s, k["c1"])
    return e2, dalpha1, k["mu"] * s["e1"] + e2


class BSMC(Controller, register=True):
    """The paper's backstepping sliding mode law, eq. (36), with sat(S2 / phi) for sgn(S2).

    Parameters
    ----------
    robot : DeltaRobot
        The controller's nominal model.
    reference : Reference
        The joint reference theta_d(t).
    """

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
        """Commanded torque of eq. (36): Mbar (-S2 (e1^T e2 + e2^T c2 e2) - eta sat(S2 / phi) + alpha1' - mu e1' - F).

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
        e2, dalpha1, S2 = sliding_surface(s, k)
        cubic = S2 * (ca.dot(s["e1"], e2) + ca.dot(e2, k["c2"] * e2))
        return s["Mbar"] @ (-cubic - k["eta"] * sat(S2 / k["phi"]) + dalpha1 - k["mu"] * s["de1"] - s["F"])
