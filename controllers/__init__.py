"""Control laws as CasADi Functions, the closed loop and its metrics.

Each law's file registers it (`class X(Controller, register=True)`); importing the files here, in this
order, fills `CONTROLLERS` in the order of the tables and figures (pd, bsp, bsmc, bsmc-lyap, ctc, stsmc).
"""

from model.errors import InputError

from .base import CONTROLLERS, Controller, Gains, GainsError

# isort: off
# registration order is import order: keep it, not the alphabet
from .pd import PD, PDGains
from .bsp import Backstepping, BSPGains
from .bsmc import BSMC, BSMCGains
from .bsmc_lyap import BSMCLyap
from .ctc import CTC, CTCGains
from .stsmc import STSMC, STSMCGains

# isort: on


def get_controller(name: str | type[Controller]) -> type[Controller]:
    """The controller class of a registered name; a Controller subclass is taken as it is."""
    if isinstance(name, type) and issubclass(name, Controller):
        return name
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise InputError(f"controller: unknown {name!r}, expected one of {', '.join(CONTROLLERS)}") from None


from .closed_loop import simulate  # noqa: E402 (the closed loop imports get_controller from here)

__all__ = [
    "BSMC", "BSMCGains", "BSMCLyap", "BSPGains", "Backstepping", "CONTROLLERS", "CTC", "CTCGains", "Controller",
    "Gains", "GainsError", "PD", "PDGains", "STSMC", "STSMCGains", "get_controller",
    "simulate",
]
