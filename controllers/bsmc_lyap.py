"""Lyapunov-consistent BSMC (docs/controllers.md): S2' = -e1 - c2 S2 - eta sat(S2 / phi).

V2' = -e1^T (c1 + mu) e1 - S2^T c2 S2 - S2^T eta sat(S2 / phi) <= 0 by construction.
"""

from __future__ import annotations

from .base import Controller
from .bsmc import BSMC, BSMCGains, sat, sliding_surface


class BSMCLyap(Controller, register=True):
    name = "bsmc-lyap"
    gains_cls = BSMCGains
    description = "Lyapunov-consistent BSMC variant"
    label = "BSMC, Lyapunov variant"
    search_space = BSMC.search_space  # the same gains, the same ranges
    # as eq. (36), but c2 multiplies S2 [rad/s] linearly here
    units = {**BSMC.units, "c2": "1/s"}

    def torque(self, s, k):
        _, dalpha1, S2 = sliding_surface(s, k)
        sliding = -s["e1"] - k["c2"] * S2 - k["eta"] * sat(S2 / k["phi"])
        return s["Mbar"] @ (sliding + dalpha1 - k["mu"] * s["de1"] - s["F"])
