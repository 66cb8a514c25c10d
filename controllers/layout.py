"""Flat vectors by name: the integrator's parameter vector, and the loops' state vectors.

Every closed-loop integrator takes one flat parameter vector p (gains, disturbance,
tuning torque limit, drive and sensing numbers), so that a new gain set or scenario
is a new p, never a new graph. `ParamLayout` is the only place that knows where
each named block sits: the graph takes its symbols by name, a run packs its
numbers by name, and nothing else slices p (the anchor is do-mpc's structured
parameters, `model.p['name']`). The loops' state vectors (the plant's states, what
a loop carries, the law's own states) and the sampled loop's output rows are laid
out the same way, as a `VectorLayout`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from model.disturbances import N_PARAMS

DRIVE_BLOCKS = (  # what the drive and the plant read (controllers/drive.py)
    ("phys", 3),  # plant [arm inertia, platform mass, arm gravity] (payload and mismatch included)
    ("tau_max", 3),  # N m, saturation
    ("viscous", 3),  # N m s/rad
    ("coulomb", 3),  # N m
    ("coulomb_eps", 1),  # rad/s, tanh smoothing of Coulomb friction
    ("v_max", 3),  # rad/s, velocity limit
)
SENSING_BLOCKS = (  # what only the sampled-data loop reads (controllers/sampled.py)
    ("delay", 1),  # 1: one-sample computation delay
    ("quant_step", 1),  # rad, encoder quantisation step; 0: none
    ("difference_velocity", 1),  # 1: the law sees the filtered difference velocity
    ("filter_alpha", 1),  # first-order filter coefficient of that difference
)


@dataclass(frozen=True)
class VectorLayout:
    """Named blocks of a flat vector, in order: ((name, size), ...); a block may be empty (size 0).

    Parameters
    ----------
    blocks : tuple of (str, int)
        The blocks' names and sizes, in the order they sit in the vector.

    Raises
    ------
    ValueError
        Two blocks share a name.
    """

    blocks: tuple[tuple[str, int], ...]

    def __post_init__(self) -> None:
        names = [n for n, _ in self.blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"layout: duplicate block names in {names}")

    @cached_property
    def _offsets(self) -> dict[str, slice]:
        out, i = {}, 0
        for name, n in self.blocks:
            out[name] = slice(i, i + n)
            i += n
        return out

    @property
    def size(self) -> int:
        return sum(n for _, n in self.blocks)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.blocks)

    def symbols(self, name: str = "p") -> tuple[ca.SX, dict[str, ca.SX]]:
        """The symbolic vector and its named blocks (views of it)."""
        p = ca.SX.sym(name, self.size)
        return p, {n: p[s] for n, s in self._offsets.items()}

    def pack(self, values: Mapping[str, object]) -> np.ndarray:
        """The numeric vector from every block by name; a scalar fills its block."""
        missing = [n for n in self.names if n not in values]
        extra = sorted(set(values) - set(self.names))
        if missing or extra:
            raise KeyError(f"parameter layout: missing {missing}, unknown {extra}")
        out = np.empty(self.size)
        for name, n in self.blocks:
            v = np.asarray(values[name], float).ravel()
            if v.size == 1:
                v = np.full(n, v[0])
            if v.size != n:
                raise ValueError(f"parameter block {name!r}: expected {n} values, got {v.size}")
            out[self._offsets[name]] = v
        return out

    def unpack(self, p) -> dict[str, np.ndarray]:
        """Named blocks of a numeric vector (copies)."""
        p = np.asarray(p, float).ravel()
        if p.size != self.size:
            raise ValueError(f"parameter vector: expected {self.size} values, got {p.size}")
        return {n: p[s].copy() for n, s in self._offsets.items()}

    def pick(self, parts: Mapping[str, ca.SX], names: tuple[tuple[str, int], ...]) -> dict[str, ca.SX]:
        """The sub-dictionary of symbolic blocks `names` (as listed in DRIVE_BLOCKS, SENSING_BLOCKS)."""
        return {n: parts[n] for n, _ in names}

    def slice(self, name: str) -> slice:
        """Where block `name` sits in the vector."""
        return self._offsets[name]

    def split(self, v) -> dict:
        """The blocks of v by name: slices of a symbolic vector, or views of a numeric array's rows (its first axis),
        in layout order.

        Raises
        ------
        ValueError
            v does not have exactly `size` entries (rows).
        """
        n = v.shape[0] if isinstance(v, np.ndarray) else v.numel()
        if n != self.size:
            raise ValueError(f"layout: expected {self.size} entries, got {n}")
        return {name: v[s] for name, s in self._offsets.items()}

    def join(self, parts: Mapping[str, object]) -> ca.SX:
        """The symbolic vector of every block by name, in layout order (the inverse of `split`).

        Raises
        ------
        KeyError
            A block is missing, or a name is not a block.
        ValueError
            A part's size is not its block's.
        """
        missing = [n for n in self.names if n not in parts]
        extra = sorted(set(parts) - set(self.names))
        if missing or extra:
            raise KeyError(f"layout: missing {missing}, unknown {extra}")
        for name, n in self.blocks:
            got = parts[name].numel() if hasattr(parts[name], "numel") else np.size(parts[name])
            if got != n:
                raise ValueError(f"block {name!r}: expected {n} entries, got {got}")
        return ca.vertcat(*(parts[n] for n in self.names))


@dataclass(frozen=True)
class ParamLayout(VectorLayout):
    """The integrator's parameter vector p: named blocks, in order: ((name, size), ...)."""

    @classmethod
    def closed_loop(cls, n_gains: int) -> ParamLayout:
        """gains, disturbance, tau_limit (the tuning limit of the excess quadrature), drive, sensing."""
        return cls((("gains", n_gains), ("disturbance", N_PARAMS), ("tau_limit", 3)) + DRIVE_BLOCKS
                   + SENSING_BLOCKS)
