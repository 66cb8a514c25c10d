"""The interface every control law shares, and validated diagonal gains.

A law is a CasADi Function `law(t, theta, dtheta, k) -> tau` built on the
controller's own nominal model and reference: it sees only measured joint
angles and velocities (docs/conventions.md); k is the gain vector from
`Gains.vector()`. Adding a controller means adding one file that subclasses
`Controller` with `register=True` and sets, besides its law, what the tables, figures
and the tuner look up: `label`, `search_space` and `units` (checked when the class
is defined); `controllers/__init__.py` imports the file, and its import order is the
order of `CONTROLLERS`.

A law may have states of its own (an integral, a filter): it sets `n_state` > 0,
reads them as `s["xc"]` in `torque` and gives their derivative in `state_rhs`.
Its `law` then takes them as a fifth input, `law(t, theta, dtheta, xc, k)`, and
the loops integrate xc with the plant (closed_loop.py: appended to the
differential states; sampled.py: one explicit Euler step per sample). Every law,
with states or without, also has `dynamics(t, theta, dtheta, xc, k) -> (tau,
xc_dot)`, which is what the loops call; for a static law xc is empty (0 x 1).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import Any, ClassVar

import casadi as ca
import numpy as np

from model import DeltaRobot
from model.errors import InputError, did_you_mean
from model.trajectories import Reference


class GainsError(InputError):
    """A gain entry that is not positive and finite; names the gain and joint."""


@dataclass(frozen=True)
class Gains:
    """Diagonal gain matrices as (3,) tuples, one entry per joint, plus scalar options.

    Subclasses list the diagonal fields in `diagonal` and scalar fields in `scalars`. Their units are
    the controller's `units` (one gains class can serve laws where a gain means something else).
    """

    diagonal: ClassVar[tuple[str, ...]] = ()
    scalars: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        for name in self.diagonal:
            raw = getattr(self, name)
            try:
                vals = tuple(float(v) for v in np.asarray(raw, dtype=float).ravel())
            except (TypeError, ValueError, OverflowError):  # an int beyond a float's range overflows
                raise GainsError(f"{name}: expected 3 numbers (one per joint), got {raw!r}") from None
            if len(vals) != 3:
                raise GainsError(f"{name}: expected 3 entries (one per joint), got {len(vals)}")
            for j, v in enumerate(vals):
                if not (math.isfinite(v) and v > 0.0):
                    raise GainsError(f"{name}[joint {j + 1}]: must be positive and finite, got {v!r}")
            object.__setattr__(self, name, vals)
        for name in self.scalars:
            v = getattr(self, name)
            if isinstance(v, bool):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise GainsError(f"{name}: must be positive and finite, got {v!r}")
            object.__setattr__(self, name, float(v))

    @classmethod
    def size(cls) -> int:
        return 3 * len(cls.diagonal) + len(cls.scalars)

    def vector(self) -> np.ndarray:
        parts = [np.asarray(getattr(self, n), float) for n in self.diagonal]
        parts += [np.array([float(getattr(self, n))]) for n in self.scalars]
        return np.concatenate(parts) if parts else np.zeros(0)

    @classmethod
    def from_vector(cls, k: Any) -> Gains:
        k = np.asarray(k, float).ravel()
        if k.size != cls.size():
            raise GainsError(f"gain vector: expected {cls.size()} entries, got {k.size}")
        kw: dict[str, Any] = {n: tuple(k[3 * i : 3 * i + 3]) for i, n in enumerate(cls.diagonal)}
        off = 3 * len(cls.diagonal)
        defaults = cls()
        for i, n in enumerate(cls.scalars):
            kw[n] = type(getattr(defaults, n))(k[off + i])
        return cls(**kw)

    @classmethod
    def symbols(cls, k: ca.SX) -> dict[str, ca.SX]:
        """Split a symbolic gain vector into named (3,) diagonals and scalars."""
        out: dict[str, ca.SX] = {n: k[3 * i : 3 * i + 3] for i, n in enumerate(cls.diagonal)}
        off = 3 * len(cls.diagonal)
        out.update({n: k[off + i] for i, n in enumerate(cls.scalars)})
        return out

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {n: [float(v) for v in getattr(self, n)] for n in self.diagonal}
        for n in self.scalars:
            v = getattr(self, n)
            d[n] = v if isinstance(v, bool) else float(v)
        return d

    @classmethod
    def from_dict(cls, data: Any, source: str = "gains") -> Gains:
        if not isinstance(data, dict):
            raise GainsError(f"{source}: expected a mapping of gain names, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            raise GainsError(f"{source}: unknown gain {unknown[0]!r}{did_you_mean(unknown[0], known)} "
                             f"(expected {', '.join(sorted(known))})")
        return cls(**data)

    def replace(self, **changes: Any) -> Gains:
        return dataclasses.replace(self, **changes)


# name -> class, in registration order (the import order of controllers/__init__.py): the order of tables and figures
CONTROLLERS: dict[str, type[Controller]] = {}


class Controller:
    """One control law. Subclasses set `name`, `gains_cls` and implement `torque`; a law with states
    also sets `n_state` and implements `state_rhs`.

    `class X(Controller, register=True)` also enters the law in `CONTROLLERS` (so the commands, the
    tables and the tuner know it) after checking what they look up: `label`, `search_space`, `units`.
    A law defined without it (a test's throwaway) needs none of them and is registered nowhere."""

    name: ClassVar[str]
    gains_cls: ClassVar[type[Gains]]
    description: ClassVar[str] = ""
    n_state: ClassVar[int] = 0  # controller states xc, integrated with the plant; 0: a static law
    label: ClassVar[str]  # the human name in tables and figures
    # diagonal gain -> (low, high): log-uniform, the same range on each joint; scalars are not tuned
    search_space: ClassVar[Mapping[str, tuple[float, float]]]
    units: ClassVar[Mapping[str, str]]  # every gain, diagonal and scalar -> its unit

    def __init_subclass__(cls, register: bool = False, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if register:
            cls.check_catalog()
            # read-only copies: a law sharing another's space (bsmc-lyap) cannot change it by accident
            cls.search_space = MappingProxyType({g: (float(lo), float(hi)) for g, (lo, hi) in cls.search_space.items()})
            cls.units = MappingProxyType(dict(cls.units))
            CONTROLLERS[cls.name] = cls

    @classmethod
    def check_catalog(cls) -> None:
        """Raise TypeError unless the class can be registered: a new name, a label, a positive range with
        low < high around the default for every diagonal gain, a unit for every gain."""
        where = cls.__qualname__
        for attr in ("name", "gains_cls", "label", "search_space", "units"):
            if not hasattr(cls, attr):
                raise TypeError(f"{where}: sets no {attr}")
        if not (isinstance(cls.name, str) and cls.name):
            raise TypeError(f"{where}: name must be a non-empty string, got {cls.name!r}")
        if cls.name in CONTROLLERS:
            raise TypeError(f"{where}: name {cls.name!r} is taken by {CONTROLLERS[cls.name].__qualname__}")
        where = f"{where} ({cls.name!r})"
        if not (isinstance(cls.gains_cls, type) and issubclass(cls.gains_cls, Gains)):
            raise TypeError(f"{where}: gains_cls must be a Gains subclass, got {cls.gains_cls!r}")
        if not (isinstance(cls.label, str) and cls.label.strip()):
            raise TypeError(f"{where}: label must be a non-empty string, got {cls.label!r}")
        for attr in ("search_space", "units"):
            if not isinstance(getattr(cls, attr), Mapping):
                raise TypeError(f"{where}: {attr} must be a mapping of gain names, got {getattr(cls, attr)!r}")
        diagonal, gains = cls.gains_cls.diagonal, cls.gains_cls.diagonal + cls.gains_cls.scalars
        for g in diagonal:
            if g not in cls.search_space:
                raise TypeError(f"{where}: search_space has no range for gain {g!r}")
        for g in cls.search_space:
            if g not in diagonal:  # a scalar would be drawn once per joint: not supported
                raise TypeError(f"{where}: search_space: {g!r} is not a diagonal gain (expected {', '.join(diagonal)})")
        for g in gains:
            unit = cls.units.get(g)
            if not (isinstance(unit, str) and unit.strip()):
                raise TypeError(f"{where}: units has no unit for gain {g!r}")
        for g in cls.units:
            if g not in gains:
                raise TypeError(f"{where}: units: unknown gain {g!r} (expected {', '.join(gains)})")
        defaults = cls.default_gains()
        for g in diagonal:
            try:
                lo, hi = (float(v) for v in cls.search_space[g])
            except (TypeError, ValueError):
                raise TypeError(f"{where}: search_space[{g!r}]: expected (low, high), got "
                                f"{cls.search_space[g]!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
                raise TypeError(f"{where}: search_space[{g!r}]: expected finite 0 < low < high, got ({lo}, {hi})")
            for j, v in enumerate(getattr(defaults, g)):
                if not lo <= v <= hi:
                    raise TypeError(f"{where}: default {g}[joint {j + 1}] = {v} outside [{lo}, {hi}]")

    def __init__(self, robot: DeltaRobot, reference: Reference) -> None:
        self.robot = robot  # the controller's nominal model
        self.reference = reference
        t = ca.SX.sym("t")
        theta = ca.SX.sym("theta", 3)
        dtheta = ca.SX.sym("dtheta", 3)
        xc = ca.SX.sym("xc", self.n_state)
        k = ca.SX.sym("k", self.gains_cls.size())
        s, kk = self.signals(t, theta, dtheta), self.gains_cls.symbols(k)
        fname = self.name.replace("-", "_")
        if self.n_state:
            s["xc"] = xc
            tau, xc_dot = self.torque(s, kk), self.state_rhs(s, kk)
            if xc_dot.shape != (self.n_state, 1):
                raise ValueError(f"{self.name}: state_rhs gives {xc_dot.shape}, expected ({self.n_state}, 1)")
            self.law = ca.Function(fname, [t, theta, dtheta, xc, k], [tau], ["t", "theta", "dtheta", "xc", "k"],
                                   ["tau"])
        else:
            tau, xc_dot = self.torque(s, kk), ca.SX(0, 1)
            self.law = ca.Function(fname, [t, theta, dtheta, k], [tau], ["t", "theta", "dtheta", "k"], ["tau"])
        self.dynamics = ca.Function(f"{fname}_dynamics", [t, theta, dtheta, xc, k], [tau, xc_dot],
                                    ["t", "theta", "dtheta", "xc", "k"], ["tau", "xc_dot"])

    def initial_xc(self) -> np.ndarray:
        """The controller states at t = 0, (n_state,): zero (an integral starts empty)."""
        return np.zeros(self.n_state)

    def signals(self, t: ca.SX, theta: ca.SX, dtheta: ca.SX) -> dict[str, ca.SX]:
        """Errors and nominal-model terms (notation of docs/controllers.md), from measurements only."""
        th_d, dth_d, ddth_d = self.reference.joint(t)
        p = self.robot.fk(theta)  # the controller's own forward kinematics
        mbar, cbar, gbar, _ = self.robot.reduced(theta, dtheta, p)
        return {
            "theta": theta, "dtheta": dtheta, "theta_d": th_d, "dtheta_d": dth_d, "ddtheta_d": ddth_d,
            "e1": theta - th_d, "de1": dtheta - dth_d,
            "Mbar": mbar, "cbar": cbar, "gbar": gbar,
            "F": ca.solve(mbar, -gbar - cbar),
        }

    def torque(self, s: dict[str, ca.SX], k: dict[str, ca.SX]) -> ca.SX:
        raise NotImplementedError

    def state_rhs(self, s: dict[str, ca.SX], k: dict[str, ca.SX]) -> ca.SX:
        """xc' (n_state, 1) from the same signals as `torque` (s["xc"] included); only for n_state > 0."""
        raise NotImplementedError(f"{self.name}: n_state = {self.n_state} needs state_rhs")

    @classmethod
    def default_gains(cls) -> Gains:
        return cls.gains_cls()


def get_controller(name: str | type[Controller]) -> type[Controller]:
    """The controller class of a registered name; a Controller subclass is taken as it is."""
    if isinstance(name, type) and issubclass(name, Controller):
        return name
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise InputError(f"controller: unknown {name!r}, expected one of {', '.join(CONTROLLERS)}") from None
