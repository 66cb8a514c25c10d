"""Lyapunov-consistent BSMC (docs/controllers.md): S2' = -e1 - c2 S2 - eta sat(S2 / phi).

V2' = -e1^T (c1 + mu) e1 - S2^T c2 S2 - S2^T eta sat(S2 / phi) <= 0 by construction.
"""

from __future__ import annotations

from .base import Controller
from .bsmc import BSMC, BSMCGains, sat, sliding_surface


class BSMCLyap(Controller, register=True):
    """The Lyapunov-consistent BSMC variant, with the gains of `BSMCGains` (c2 in 1/s here).

    Parameters
    ----------
    robot : DeltaRobot
        The controller's nominal model.
    reference : Reference
        The joint reference theta_d(t).
    """

    name = "bsmc-lyap"
    gains_cls = BSMCGains
    description = "Lyapunov-consistent BSMC variant"
    label = "BSMC, Lyapunov variant"
    search_space = BSMC.search_space  # the same gains, the same ranges
    # as eq. (36), but c2 multiplies S2 [rad/s] linearly here
    units = {**BSMC.units, "c2": "1/s"}

    def torque(self, s, k):
        """Commanded torque Mbar (-e1 - c2 S2 - eta sat(S2 / phi) + alpha1' - mu e1' - F).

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
        _, dalpha1, S2 = sliding_surface(s, k)
        sliding = -s["e1"] - k["c2"] * S2 - k["eta"] * sat(S2 / k["phi"])
        return s["Mbar"] @ (sliding + dalpha1 - k["mu"] * s["de1"] - s["F"])
