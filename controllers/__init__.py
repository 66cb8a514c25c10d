"""Control laws as CasADi Functions, the closed loop and its metrics.

Each law's file registers it (`class X(Controller, register=True)`); importing the files here, in this
order, fills `CONTROLLERS` in the order of the tables and figures (pd, bsp, bsmc, bsmc-lyap, ctc, stsmc).
"""

from .base import CONTROLLERS, Controller, Gains, GainsError, get_controller

# isort: off
# registration order is import order: keep it, not the alphabet
from .pd import PD, PDGains
from .bsp import Backstepping, BSPGains
from .bsmc import BSMC, BSMCGains
from .bsmc_lyap import BSMCLyap
from .ctc import CTC, CTCGains
from .stsmc import STSMC, STSMCGains

# isort: on

from .closed_loop import simulate  # after the laws: registration order is import order

__all__ = [
    "BSMC", "BSMCGains", "BSMCLyap", "BSPGains", "Backstepping", "CONTROLLERS", "CTC", "CTCGains", "Controller",
    "Gains", "GainsError", "PD", "PDGains", "STSMC", "STSMCGains", "get_controller",
    "simulate",
]
