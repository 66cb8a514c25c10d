"""What the multibody engine models (pinocchio_delta, mujoco_delta) share with the cross-check
(studies/crosscheck.py): which engines there are and how to load one lazily, the run both sides do, the
comparison grid and the arms' geometry and lumped masses, built from DeltaParams alone."""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from model import DeltaParams
from model.errors import InputError
from model.params import ALPHA

ENGINES = ("pinocchio", "mujoco")
MODULES = {"pinocchio": "pinocchio", "mujoco": "mujoco"}  # engine -> Python module
PACKAGES = {"pinocchio": "pin", "mujoco": "mujoco"}  # engine -> package on the index
INSTALL_HINT = 'pip install -e ".[crosscheck]"'

GRID_DT = 1e-3  # s, the grid on which theta is compared


class EngineMissing(RuntimeError):
    """An engine's package is not installed; the message names the pip command."""


def available(engine: str) -> bool:
    """The engine's module imports (a package that is absent or fails to load counts as missing)."""
    try:
        importlib.import_module(MODULES[engine])
    except ImportError:
        return False
    return True


def require(engine: str):
    """The engine's module, or EngineMissing with the install hint."""
    if engine not in MODULES:
        raise InputError(f"engine: unknown {engine!r}, expected one of {', '.join(ENGINES)}")
    if not available(engine):
        raise EngineMissing(f"{engine} is not installed (package {PACKAGES[engine]!r}); install the crosscheck "
                            f"extra: {INSTALL_HINT}")
    return importlib.import_module(MODULES[engine])


# ---------------------------------------------------------------------------------------------- runs
class StageTorque:
    """A CasADi Function (t, theta, dtheta) -> (3,) evaluated through its buffer: an engine calls it at every
    integrator stage, and the buffer costs 5 us a call where the usual call costs 50."""

    def __init__(self, f: ca.Function) -> None:
        self.function = f
        self._t, self._theta, self._dtheta, self._out = np.zeros(1), np.zeros(3), np.zeros(3), np.zeros(3)
        self._buf, self._eval = f.buffer()
        for i, a in enumerate((self._t, self._theta, self._dtheta)):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self._out))

    def __call__(self, t: float, theta, dtheta) -> np.ndarray:
        self._t[0] = t
        self._theta[:] = theta
        self._dtheta[:] = dtheta
        self._eval()
        return self._out.copy()


@dataclass
class Run:
    """One run both sides do. torque: (t, theta, dtheta) -> tau (3,) N m (open-loop input or control law);
    dist: t -> d (3,) N m, entering as M s'' = tau - g - Phi^T lambda - d; theta: the workbench's (N, 3) rad on
    t = 0:GRID_DT:duration."""

    label: str
    duration: float
    theta0: np.ndarray
    dtheta0: np.ndarray
    torque: ca.Function
    dist: ca.Function
    theta: np.ndarray
    workbench: str  # what produced theta

    @property
    def t(self) -> np.ndarray:
        return np.linspace(0.0, self.duration, self.theta.shape[0])

    def net_torque(self, sign: float = 1.0) -> StageTorque:
        """tau - sign * d, the joint torque the engine applies; sign = -1 is the sign check."""
        t, th, dth = ca.SX.sym("t"), ca.SX.sym("theta", 3), ca.SX.sym("dtheta", 3)
        return StageTorque(ca.Function("net_torque", [t, th, dth], [self.torque(t, th, dth) - sign * self.dist(t)]))


def steps_per_sample(dt: float) -> int:
    """Fixed steps per GRID_DT; ValueError unless dt divides it."""
    if not (np.isfinite(dt) and 0.0 < dt <= GRID_DT):
        raise InputError(f"dt: expected 0 < dt <= {GRID_DT} s, got {dt!r}")
    n = int(round(GRID_DT / dt))
    if abs(n * dt - GRID_DT) > 1e-12:
        raise InputError(f"dt: {GRID_DT} s must be a whole number of steps, got dt = {dt!r}")
    return n


def grid_points(duration: float) -> int:
    n = int(round(duration / GRID_DT))
    if not (n >= 1 and abs(n * GRID_DT - duration) < 1e-9):
        raise InputError(f"duration: expected a positive multiple of {GRID_DT} s, got {duration!r}")
    return n



def arm_geometry(i: int) -> tuple[np.ndarray, np.ndarray]:
    """u_i (radial, the arm at theta = 0) and v_i (the hinge axis: +theta lowers the arm)."""
    a = ALPHA[i]
    return np.array([math.cos(a), math.sin(a), 0.0]), np.array([-math.sin(a), math.cos(a), 0.0])


def arm_body(P: DeltaParams) -> tuple[float, float, float]:
    """Mass (kg), centre of mass from the hinge (m) and inertia about the centre of mass (kg m^2) of one arm
    with m_b at the elbow: m1 + m_b; (m1 L1/2 + m_b L1) / (m1 + m_b); I_ly + m_b L1^2 - mass c^2."""
    mass = P.m1 + P.m_b
    com = (0.5 * P.m1 * P.L1 + P.m_b * P.L1) / mass
    return mass, com, float(P.I_ly) + P.m_b * P.L1**2 - mass * com**2

