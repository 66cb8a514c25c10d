"""Super-twisting sliding mode on s = e1' + Lambda e1, on top of the model-based terms:

    tau = Mbar (theta_d'' - Lambda e1' + u) + Cbar theta' + gbar,
    u   = -k1 |s|^(1/2) sign(s) + v,    v' = -k2 sign(s)    (elementwise),

v (rad/s^2) being the law's own state (n_state = 3, v(0) = 0). With the plant
Mbar theta'' + Cbar theta' + gbar + d = tau and an exact model, s' = u + w with w = -Mbar^-1 d:
(s, v + w) is the super-twisting algorithm perturbed by w'.

One diagonal Lambda instead of the backstepping pair (c1, mu): the surface S2 = e1' + (c1 + mu) e1 is
this surface with Lambda = c1 + mu, so the pair would leave the tuner a redundant direction.

sign is smoothed, since the continuous loop cannot integrate the exact sign (IDAS stalls where s
first reaches 0): sign(s) -> s / (s^2 + eps^2)^(1/2) and |s|^(1/2) sign(s) -> s / (s^2 + eps^2)^(1/4),
the exact terms for |s| >> eps and, inside the layer, a linear PI on s (gains k1 eps^(-1/2), k2 / eps).
eps is a scalar gain like BSMC's phi, not tuned; a gains file may set it as small as wanted in the
sampled loop. Conditions, figures and the choice of the defaults: docs/controllers.md, "Super-twisting".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca

from .base import Controller, Gains


@dataclass(frozen=True)
class STSMCGains(Gains):
    """Super-twisting gains; the defaults are not in the paper.

    The defaults meet Levant's and Moreno-Osorio's sufficient conditions for a perturbation rate
    bound L = 15 rad/s^3 on every joint (docs/controllers.md, "Super-twisting sliding mode").

    Parameters
    ----------
    lam : tuple of 3 float, optional
        Lambda of the surface s = e1' + Lambda e1 per joint, 1/s.
    k1 : tuple of 3 float, optional
        Gain of the |s|^(1/2) sign(s) term per joint, (rad/s)^(1/2)/s.
    k2 : tuple of 3 float, optional
        Gain of the integral v' = -k2 sign(s) per joint, rad/s^3.
    eps : float, optional
        Width of the smoothed sign, rad/s (not tuned).

    Raises
    ------
    GainsError
        If a diagonal does not have 3 entries or an entry is not positive and finite.
    """

    diagonal: ClassVar[tuple[str, ...]] = ("lam", "k1", "k2")
    scalars: ClassVar[tuple[str, ...]] = ("eps",)
    lam: tuple[float, float, float] = (60.0, 10.0, 10.0)  # the surface s = e1' + lam e1
    k1: tuple[float, float, float] = (200.0, 20.0, 20.0)
    k2: tuple[float, float, float] = (200.0, 200.0, 200.0)
    eps: float = 1e-2  # width of the smoothed sign (not tuned)


def sliding_variable(s, k):
    """The sliding variable s = e1' + Lambda e1.

    Parameters
    ----------
    s : dict of str to casadi.SX
        The signals of `Controller.signals`.
    k : dict of str to casadi.SX
        The symbolic gains of `STSMCGains` by name (lam is read).

    Returns
    -------
    casadi.SX
        (3,), rad/s.
    """
    return s["de1"] + k["lam"] * s["e1"]


def smooth_sign(x, eps):
    """x / (x^2 + eps^2)^(1/2): sign(x) for |x| >> eps, smooth, slope 1/eps at 0.

    Parameters
    ----------
    x : casadi.SX
        Any shape, in the unit of eps.
    eps : casadi.SX or float
        Width of the smoothing, > 0.

    Returns
    -------
    casadi.SX
        The same shape as x, in (-1, 1).
    """
    return x / ca.sqrt(x * x + eps * eps)


def smooth_sqrt_sign(x, eps):
    """x / (x^2 + eps^2)^(1/4): |x|^(1/2) sign(x) for |x| >> eps, smooth, slope eps^(-1/2) at 0.

    Parameters
    ----------
    x : casadi.SX
        Any shape, in the unit of eps.
    eps : casadi.SX or float
        Width of the smoothing, > 0.

    Returns
    -------
    casadi.SX
        The same shape as x, in the unit of x^(1/2).
    """
    return x / ca.sqrt(ca.sqrt(x * x + eps * eps))


class STSMC(Controller, register=True):
    """Super-twisting sliding mode with a smoothed sign; its integral v is a controller state.

    Parameters
    ----------
    robot : DeltaRobot
        The controller's nominal model.
    reference : Reference
        The joint reference theta_d(t).
    """

    name = "stsmc"
    gains_cls = STSMCGains
    description = "super-twisting sliding mode on s = e1' + Lambda e1"
    label = "Super-twisting SMC"
    # k2 from 20 rad/s^3: above the scenario-2 bound L = 15 of the perturbation's rate (docs/controllers.md)
    search_space = {"lam": (0.5, 300.0), "k1": (1.0, 1e3), "k2": (20.0, 1e4)}
    # s in rad/s; u = -k1 |s|^(1/2) sign(s) + v in rad/s^2 (inside Mbar), v' = -k2 sign(s)
    units = {"lam": "1/s", "k1": "(rad/s)^(1/2)/s", "k2": "rad/s^3", "eps": "rad/s"}
    n_state = 3  # v, the super-twisting integral (rad/s^2)

    def torque(self, s, k):
        """Commanded torque Mbar (theta_d'' - Lambda e1' + u) + Cbar theta' + gbar.

        Parameters
        ----------
        s : dict of str to casadi.SX
            The signals of `Controller.signals`, with the state v as s["xc"] (3,), rad/s^2.
        k : dict of str to casadi.SX
            The symbolic gains by name (`Gains.symbols`).

        Returns
        -------
        casadi.SX
            tau (3,), N m.
        """
        sv = sliding_variable(s, k)
        u = -k["k1"] * smooth_sqrt_sign(sv, k["eps"]) + s["xc"]
        return s["Mbar"] @ (s["ddtheta_d"] - k["lam"] * s["de1"] + u - s["F"])

    def state_rhs(self, s, k):
        """The derivative of the integral, v' = -k2 sign(s) with the smoothed sign.

        Parameters
        ----------
        s : dict of str to casadi.SX
            The signals of `Controller.signals`, s["xc"] included.
        k : dict of str to casadi.SX
            The symbolic gains by name (`Gains.symbols`).

        Returns
        -------
        casadi.SX
            v' (3, 1), rad/s^3.
        """
        return -k["k2"] * smooth_sign(sliding_variable(s, k), k["eps"])
