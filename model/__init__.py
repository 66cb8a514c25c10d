"""Delta robot model: parameters, kinematics, the two DAE formulations, references, scenarios."""

from .params import DeltaParams, ParamsError
from .robot import SINGULAR_COND, DeltaRobot, UnreachableError

__all__ = ["DeltaParams", "DeltaRobot", "ParamsError", "SINGULAR_COND", "UnreachableError"]
