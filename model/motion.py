"""The user's motion: a path from a CSV table, and the standard pick-and-place cycle (docs/motion.md).

Both are frozen, hashable values that shape the closed-loop graph like a named path does
(`LoopSettings.trajectory`), each with `path(t)`: a CasADi SX expression of t (s) -> p (3,) m, from
which the joint references follow by the inverse kinematics and AD (model/trajectories.py).

- `TablePath`: a clamped quintic spline through every row of a `t,x,y,z` table (C4, so the acceleration
  is continuous); it starts at rest at the first row and ends at rest at the last, then holds the last row.
- `PickCycle`: up, across, down, a dwell at the place point, and back, each move rest to rest on a
  jerk-limited profile (corners not blended), repeated; a lead-in move from home to the pick point first.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .errors import InputError

TABLE_COLUMNS = ("t", "x", "y", "z")  # s, m, m, m
MIN_ROWS = 2
CHECK_RATE = 2000.0  # Hz: a file path is checked against the workspace between its rows on this grid
HOME = np.array([0.0, 0.0, -0.7])  # m, the start pose (as model.trajectories.HOME)


class PathError(InputError):
    """A path file or a pick cycle that cannot be used; the message names the row, the time or the field."""


# ---------------------------------------------------------------------- the table path
def _quintic(h: float) -> np.ndarray:
    """(6, 6) M with coefficients c = M @ [p0, v0, a0, p1, v1, a1] of p(tau) = sum c_i tau^i on [0, h]."""
    A = np.array([
        [1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0],
        [1, h, h**2, h**3, h**4, h**5], [0, 1, 2 * h, 3 * h**2, 4 * h**3, 5 * h**4],
        [0, 0, 2, 6 * h, 12 * h**2, 20 * h**3],
    ], float)
    return np.linalg.inv(A)


def quintic_spline(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Coefficients (n-1, 6, k) of the clamped quintic spline through (t, y): C4 at the rows, velocity and
    acceleration zero at the first and last row. Segment i is sum_j c[i, j] (tau)^j, tau = t - t[i].

    The unknowns are the velocity and acceleration at the inner rows; continuity of the third and fourth
    derivative there gives a block-tridiagonal system (2x2 blocks), solved by block elimination.
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float).reshape(len(t), -1)
    n, k = y.shape
    Ms = [_quintic(h) for h in np.diff(t)]
    # derivative rows at the start (tau = 0) and end (tau = h) of a segment: jerk and snap
    def rows(i: int, end: bool) -> np.ndarray:
        h = t[i + 1] - t[i] if end else 0.0
        d3 = np.array([0, 0, 0, 6, 24 * h, 60 * h**2])
        d4 = np.array([0, 0, 0, 0, 24, 120 * h])
        return np.vstack([d3, d4]) @ Ms[i]  # (2, 6) on [p0, v0, a0, p1, v1, a1]

    m = n - 2  # inner rows
    coef_va = np.zeros((n, 2, k))  # v, a at every row (zero at the ends)
    if m > 0:
        # at inner row r (1..n-2): rows(r-1, end) @ [y_{r-1}, va_{r-1}, y_r, va_r] = rows(r, start) @ [y_r, va_r, ...]
        L, D, U, B = [], [], [], []
        for r in range(1, n - 1):
            E, S = rows(r - 1, True), rows(r, False)
            # E @ [p_{r-1}, v_{r-1}, a_{r-1}, p_r, v_r, a_r] - S @ [p_r, v_r, a_r, p_{r+1}, v_{r+1}, a_{r+1}] = 0
            L.append(E[:, 1:3])
            D.append(E[:, 4:6] - S[:, 1:3])
            U.append(-S[:, 4:6])
            B.append(-(np.outer(E[:, 0], y[r - 1]) + np.outer(E[:, 3] - S[:, 0], y[r]) - np.outer(S[:, 3], y[r + 1])))
        # block Thomas: forward elimination, then back substitution
        Dp, Bp = [D[0]], [B[0]]
        for i in range(1, m):
            w = L[i] @ np.linalg.inv(Dp[i - 1])
            Dp.append(D[i] - w @ U[i - 1])
            Bp.append(B[i] - w @ Bp[i - 1])
        x = [None] * m
        x[m - 1] = np.linalg.solve(Dp[m - 1], Bp[m - 1])
        for i in range(m - 2, -1, -1):
            x[i] = np.linalg.solve(Dp[i], Bp[i] - U[i] @ x[i + 1])
        coef_va[1:-1] = np.asarray(x)
    out = np.empty((n - 1, 6, k))
    for i in range(n - 1):
        ends = np.vstack([y[i], coef_va[i, 0], coef_va[i, 1], y[i + 1], coef_va[i + 1, 0], coef_va[i + 1, 1]])
        out[i] = Ms[i] @ ends
    return out


def _piecewise_poly(t: ca.SX, knots: np.ndarray, coef: np.ndarray) -> ca.SX:
    """sum_j c_j(t) (t - t_k(t))^j with the segment's coefficients selected by steps at the inner knots.

    Steps have zero derivative, so AD in t sees only the local polynomial. coef: (n-1, 6, k)."""
    c = [ca.SX(ca.DM(coef[0, j])) for j in range(coef.shape[1])]
    start = ca.SX(float(knots[0]))
    for i in range(1, len(knots) - 1):
        step = t >= float(knots[i])
        start = start + step * float(knots[i] - knots[i - 1])
        for j in range(coef.shape[1]):
            dj = coef[i, j] - coef[i - 1, j]
            if np.any(dj != 0.0):
                c[j] = c[j] + step * ca.DM(dj)
    tau = t - start
    out = c[-1]
    for cj in reversed(c[:-1]):  # Horner
        out = out * tau + cj
    return out


@dataclass(frozen=True)
class TablePath:
    """A platform path through the rows of a table, as a clamped quintic spline (continuous acceleration).

    Before t[0] = 0 there is nothing (runs start at t = 0); the path starts at rest at the first row, ends
    at rest at the last and holds the last row after it.

    Parameters
    ----------
    rows : tuple of tuple of float
        (t s, x m, y m, z m) per row; t starts at 0 and increases strictly.
    source : str, optional
        Where the rows came from (a file name), for messages only: two tables with the same rows are equal.
    """

    rows: tuple[tuple[float, float, float, float], ...]
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        arr = check_rows(self.rows, self.source or "trajectory")
        object.__setattr__(self, "rows", tuple(tuple(float(v) + 0.0 for v in r) for r in arr))  # -0.0 as 0.0

    # -------------------------------------------------------------- reading
    @classmethod
    def from_csv(cls, path: str | os.PathLike[str]) -> TablePath:
        """Read a `t,x,y,z` CSV (s, m) with a header; other columns are ignored.

        Raises
        ------
        PathError
            A missing file or column, a value that is not a finite number (naming its row), t not starting
            at 0 or not increasing, fewer than `MIN_ROWS` rows.
        """
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise PathError(f"trajectory: cannot read {p}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise PathError(f"trajectory: {p}: not a text CSV file") from None
        return cls(read_table(text, str(p)), source=p.name)

    @property
    def array(self) -> np.ndarray:
        """The rows as an (n, 4) array: t s, x, y, z m."""
        return np.asarray(self.rows, float)

    @property
    def digest(self) -> str:
        """sha256 of the rows (the values as float64), the path's identity."""
        return hashlib.sha256(self.array.astype("<f8").tobytes()).hexdigest()

    @property
    def name(self) -> str:
        return f"csv-{self.digest[:8]}"

    def __str__(self) -> str:
        return self.name

    @property
    def end_time(self) -> float:
        """s, the last row's time: the path holds still after it."""
        return self.rows[-1][0]

    # -------------------------------------------------------------- the path
    def coefficients(self) -> np.ndarray:
        """(n-1, 6, 3) spline coefficients per segment (see `quintic_spline`)."""
        a = self.array
        return quintic_spline(a[:, 0], a[:, 1:4])

    def path(self, t: ca.SX) -> ca.SX:
        """p(t) (3,), m: the spline, held at the last row after it."""
        a = self.array
        tt = ca.fmin(ca.fmax(t, 0.0), float(a[-1, 0]))
        return _piecewise_poly(tt, a[:, 0], self.coefficients())

    def sample(self, ts: np.ndarray, order: int = 0) -> np.ndarray:
        """The spline or its `order`-th derivative at the times ts (N,), numerically: (N, 3)."""
        a = self.array
        coef = self.coefficients()
        ts = np.clip(np.asarray(ts, float), 0.0, a[-1, 0])
        i = np.clip(np.searchsorted(a[:, 0], ts, side="right") - 1, 0, len(a) - 2)
        tau = ts - a[i, 0]
        out = np.zeros((len(ts), 3))
        for j in range(order, 6):
            f = math.factorial(j) / math.factorial(j - order)
            out += f * coef[i, j] * tau[:, None] ** (j - order)
        return out

    def config(self) -> dict[str, Any]:
        """How a study and a YAML record the path: the rows themselves, so that it replays without the file."""
        return {"kind": "table", "name": self.name, "sha256": self.digest,
                "columns": list(TABLE_COLUMNS), "rows": [list(r) for r in self.rows]}


def read_table(text: str, source: str) -> np.ndarray:
    """The (n, 4) rows of a `t,x,y,z` CSV text; a PathError names `source` and the row (1 = the header)."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise PathError(f"trajectory: {source}: empty file, expected a header t,x,y,z and rows") from None
    names = [h.strip().lower() for h in header]
    dup = sorted({c for c in TABLE_COLUMNS if names.count(c) > 1})
    if dup:
        raise PathError(f"trajectory: {source}: row 1: column {dup[0]} appears {names.count(dup[0])} times")
    missing = [c for c in TABLE_COLUMNS if c not in names]
    if missing:
        raise PathError(f"trajectory: {source}: missing column {', '.join(missing)} (the header has "
                        f"{', '.join(repr(h) for h in header) or 'nothing'}; expected t,x,y,z in s and m)")
    idx = [names.index(c) for c in TABLE_COLUMNS]
    rows = []
    blank = None
    for line, rec in enumerate(reader, start=2):
        if not rec or all(not c.strip() for c in rec):
            blank = blank or line  # trailing blank lines are fine; one between rows would shift their numbers
            continue
        if blank is not None:
            raise PathError(f"trajectory: {source}: row {blank}: an empty row between rows")
        if len(rec) > len(header):
            raise PathError(f"trajectory: {source}: row {line}: {len(rec)} fields, the header has {len(header)}")
        vals = []
        for c, i in zip(TABLE_COLUMNS, idx):
            cell = rec[i].strip() if i < len(rec) else ""
            try:
                v = float(cell)
            except ValueError:
                raise PathError(f"trajectory: {source}: row {line}: {c} = {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise PathError(f"trajectory: {source}: row {line}: {c} = {cell!r} is not a finite number")
            vals.append(v)
        rows.append(vals)
    arr = check_rows(rows, source, first_line=2)
    if np.max(np.abs(arr[:, 1:])) > 10.0:  # no Delta robot reaches 10 m: the table is in mm
        raise PathError(f"trajectory: {source}: positions up to {np.max(np.abs(arr[:, 1:])):g}: x, y, z are in m, "
                        "not mm")
    return arr


def check_rows(rows: Any, source: str, first_line: int = 1) -> np.ndarray:
    """Check a table's rows (n, 4): finite, t from 0 strictly increasing, at least MIN_ROWS; first_line: the
    number a message gives the first row (2 in a CSV file, after its header)."""
    try:
        arr = np.asarray(rows, float)
    except (TypeError, ValueError):
        raise PathError(f"trajectory: {source}: expected rows of t, x, y, z numbers") from None
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise PathError(f"trajectory: {source}: expected rows of 4 numbers t, x, y, z, got shape {arr.shape}")
    if len(arr) < MIN_ROWS:
        raise PathError(f"trajectory: {source}: {len(arr)} row(s), expected at least {MIN_ROWS}")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise PathError(f"trajectory: {source}: row {bad[0] + first_line}: not a finite number")
    if arr[0, 0] != 0.0:
        raise PathError(f"trajectory: {source}: row {first_line}: t = {arr[0, 0]:g} s, expected the first row "
                        "at t = 0")
    dec = np.flatnonzero(np.diff(arr[:, 0]) <= 0)
    if dec.size:
        r = dec[0] + 1
        raise PathError(f"trajectory: {source}: row {r + first_line}: t = {arr[r, 0]:g} s does not increase "
                        f"(the row before has t = {arr[r - 1, 0]:g} s)")
    return arr


# ---------------------------------------------------------------------- the pick cycle
DELTA = 1.0 / 8.0  # jerk phase of a move as a fraction of its time (accel ramps up over 1/8, holds 1/4, ...)


def _profile_pieces() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rest-to-rest profile s(u) on u in [0, 1]: jerk +J, 0, -J, -J, 0, +J over breaks 0, d, 1/2 - d,
    1/2, 1/2 + d, 1 - d, 1 (a trapezoidal acceleration: continuous, jerk bounded), J such that s(1) = 1.
    Returns breaks (7,), jerks (6,) and the state (s, v, a) at each break (7, 3)."""
    d = DELTA
    breaks = np.array([0, d, 0.5 - d, 0.5, 0.5 + d, 1 - d, 1.0])
    jerks = np.array([1.0, 0.0, -1.0, -1.0, 0.0, 1.0])
    state = np.zeros((7, 3))
    for i, j in enumerate(jerks):
        h = breaks[i + 1] - breaks[i]
        s, v, a = state[i]
        state[i + 1] = (s + v * h + a * h**2 / 2 + j * h**3 / 6, v + a * h + j * h**2 / 2, a + j * h)
    J = 1.0 / state[-1, 0]
    return breaks, jerks * J, state * J


_BREAKS, _JERKS, _STATE = _profile_pieces()
PEAK_ACCEL = float(np.max(np.abs(_STATE[:, 2])))  # of s(u): peak |s''| for a unit move in unit time
PEAK_SPEED = float(np.max(_STATE[:, 1]))


def profile(u: ca.SX) -> ca.SX:
    """The move profile s(u), 0 before u = 0 and 1 after u = 1 (C2 throughout)."""
    u = ca.fmin(ca.fmax(u, 0.0), 1.0)
    out = ca.SX(0.0)
    for i in range(6):  # the piece u falls in, by steps at its breaks (zero derivative)
        lo, hi = _BREAKS[i], _BREAKS[i + 1]
        s, v, a = _STATE[i]
        h = u - lo
        piece = s + v * h + a * h**2 / 2 + _JERKS[i] * h**3 / 6
        inside = (u >= lo) * (u < hi) if i < 5 else (u >= lo)
        out = out + inside * piece
    return out


def profile_np(u: np.ndarray, order: int = 0) -> np.ndarray:
    """s(u) or its derivative in u, numerically."""
    u = np.clip(np.asarray(u, float), 0.0, 1.0)
    i = np.clip(np.searchsorted(_BREAKS, u, side="right") - 1, 0, 5)
    h = u - _BREAKS[i]
    s, v, a = _STATE[i].T
    j = _JERKS[i]
    return [s + v * h + a * h**2 / 2 + j * h**3 / 6, v + a * h + j * h**2 / 2, a + j * h, j][order]


@dataclass(frozen=True)
class Move:
    """One rest-to-rest move of a cycle: from `start` by `delta` (m) over [t0, t0 + duration] (s)."""

    name: str
    t0: float
    duration: float
    start: tuple[float, float, float]
    delta: tuple[float, float, float]

    @property
    def end(self) -> tuple[float, float, float]:
        return tuple(a + b for a, b in zip(self.start, self.delta))


@dataclass(frozen=True)
class PickCycle:
    """The standard pick-and-place test cycle: `up`, `across` and `down` (m), a dwell at the place point, then
    back the same way with a dwell at the pick point; repeated with period `cycle_time` (s).

    The cycle is centred on the axis and runs along x, pick at x = -across/2, place at +across/2, both at
    height `z`. Each move is rest to rest on the same jerk-limited profile (`profile`: trapezoidal
    acceleration, ramps of 1/8 of the move); corners are not blended (the platform stops at each). Move times
    go as the square root of their length, so every move reaches the same peak acceleration. Before the
    first cycle a lead-in move, on the across move's profile, brings the platform from home to the pick point;
    the path thus starts at home at rest (so `--start home` and `reference` coincide).

    Parameters
    ----------
    cycle_time : float
        s, one pick-to-place-and-back period, dwells included.
    up, across, down : float
        m, the strokes.
    dwell : float
        s, at rest at the place point and again at the pick point.
    z : float
        m, the height of the pick and place points.
    """

    cycle_time: float = 1.0  # s
    up: float = 0.025  # m
    across: float = 0.305  # m
    down: float = 0.025  # m
    dwell: float = 0.1  # s
    z: float = -0.7  # m

    def __post_init__(self) -> None:
        for name in ("cycle_time", "up", "across", "down", "dwell"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise PathError(f"{name}: expected a number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not (isinstance(self.z, (int, float)) and math.isfinite(self.z) and self.z < 0):
            raise PathError(f"z: expected a height below the base (< 0 m), got {self.z!r}")
        object.__setattr__(self, "z", float(self.z))
        if self.across <= 0:
            raise PathError(f"across: expected a stroke > 0 m, got {self.across!r}")
        if self.up != self.down:  # the cycle goes up by `up` and down by `down` at each end: it must close
            raise PathError(f"down: expected the same stroke as up ({1e3 * self.up:g} mm) so that the cycle "
                            f"closes, got {1e3 * self.down:g} mm")
        if self.cycle_time <= 2 * self.dwell:
            raise PathError(f"cycle_time: {self.cycle_time:g} s leaves no time for the moves after two dwells of "
                            f"{self.dwell:g} s")

    @property
    def name(self) -> str:
        tag = f"pick{self.cycle_time:g}"
        if (self.up, self.across, self.down) != (0.025, 0.305, 0.025):
            tag += f"-{1e3 * self.up:g}x{1e3 * self.across:g}x{1e3 * self.down:g}"
        if self.dwell != 0.1:
            tag += f"-dwell{self.dwell:g}"
        if self.z != -0.7:
            tag += f"-z{self.z:g}"
        return tag

    def __str__(self) -> str:
        return self.name

    def replace(self, **kw: Any) -> PickCycle:
        return dataclasses.replace(self, **kw)

    @property
    def pick_point(self) -> np.ndarray:
        return np.array([-self.across / 2, 0.0, self.z])

    @property
    def place_point(self) -> np.ndarray:
        return np.array([self.across / 2, 0.0, self.z])

    def _k(self) -> float:
        """s/sqrt(m): move time = k sqrt(length)."""
        lengths = [self.up, self.across, self.down]
        return (self.cycle_time - 2 * self.dwell) / (2 * sum(math.sqrt(h) for h in lengths))

    @property
    def lead_in(self) -> Move:
        d = self.pick_point - HOME
        T = self._k() * math.sqrt(self.across) if np.linalg.norm(d) > 0 else 0.0
        return Move("lead-in", 0.0, T, tuple(float(x) for x in HOME), tuple(float(x) for x in d))

    def moves(self) -> list[Move]:
        """The six moves of the first cycle, in order, times from the start of the run."""
        k = self._k()
        t = self.lead_in.duration
        p = self.pick_point.copy()
        out = []
        plan = [("up at pick", (0, 0, self.up)), ("across", (self.across, 0, 0)),
                ("down at place", (0, 0, -self.down)), None,
                ("up at place", (0, 0, self.up)), ("back", (-self.across, 0, 0)),
                ("down at pick", (0, 0, -self.down)), None]
        for step in plan:
            if step is None:
                t += self.dwell
                continue
            name, d = step
            if not np.linalg.norm(d) > 0:
                continue  # a stroke of zero (no lift): no move
            T = k * math.sqrt(np.linalg.norm(d))
            out.append(Move(name, t, T, tuple(float(x) for x in p), tuple(float(x) for x in d)))
            p = p + np.asarray(d, float)
            t += T
        return out

    @property
    def arrival(self) -> Move:
        """The move that arrives at the place point (down at place; across where there is no lift)."""
        return [m for m in self.moves() if m.name in ("across", "down at place")][-1]

    def place_arrivals(self, duration: float) -> list[float]:
        """s: the ends of the moves down at the place point whose dwell ends within [0, duration]."""
        down = self.arrival
        first = down.t0 + down.duration
        n = int(math.floor((duration - first - self.dwell) / self.cycle_time + 1e-9)) + 1
        return [first + i * self.cycle_time for i in range(max(n, 0))]

    def path(self, t: ca.SX) -> ca.SX:
        """p(t) (3,), m."""
        lead = self.lead_in
        p = ca.DM(HOME) + ca.DM(lead.delta) * (profile(t / lead.duration) if lead.duration > 0 else 1.0)
        tau = ca.fmod(t - lead.duration, self.cycle_time)
        tau = ca.if_else(t - lead.duration < 0, -1.0, tau)  # before the first cycle: no cycle move has begun
        for m in self.moves():
            p = p + ca.DM(m.delta) * profile((tau - (m.t0 - lead.duration)) / m.duration)
        return p

    def sample(self, ts: np.ndarray, order: int = 0) -> np.ndarray:
        """p(t) or its `order`-th time derivative (order <= 2) at ts (N,), numerically: (N, 3)."""
        ts = np.asarray(ts, float)
        lead = self.lead_in
        out = np.zeros((len(ts), 3)) + (HOME if order == 0 else 0.0)
        if lead.duration > 0:
            out += np.outer(profile_np(ts / lead.duration, order) / lead.duration**order, lead.delta)
        rel = ts - lead.duration
        tau = np.where(rel < 0, -1.0, np.mod(rel, self.cycle_time))
        for m in self.moves():
            u = (tau - (m.t0 - lead.duration)) / m.duration
            val = profile_np(u, order) / m.duration**order
            if order > 0:
                val = np.where((u > 0) & (u < 1), val, 0.0)
            out += np.outer(val, m.delta)
        return out

    def config(self) -> dict[str, Any]:
        return {"kind": "pick", "name": self.name, "cycle_time": self.cycle_time, "up": self.up, "across": self.across,
                "down": self.down, "dwell": self.dwell, "z": self.z}


PATH_KINDS = {"table": TablePath, "pick": PickCycle}


def path_from_config(cfg: Any, source: str = "trajectory") -> TablePath | PickCycle:
    """A path from what `config()` recorded (a study's config, a YAML's `tuned.trajectory`)."""
    if not isinstance(cfg, dict) or cfg.get("kind") not in PATH_KINDS:
        raise PathError(f"{source}: expected a path name or a mapping with kind {' or '.join(PATH_KINDS)}, "
                        f"got {cfg!r}")
    if cfg["kind"] == "table":
        known = {"kind", "name", "source", "sha256", "columns", "rows"}
        extra = sorted(set(cfg) - known)
        if extra or "rows" not in cfg:
            raise PathError(f"{source}: unknown key {extra[0]!r}" if extra else f"{source}: no rows")
        path = TablePath(cfg["rows"], source=str(cfg.get("source") or ""))
        if cfg.get("sha256") not in (None, path.digest):
            raise PathError(f"{source}: the rows do not match their recorded sha256 (the file was edited)")
        return path
    kw = {k: v for k, v in cfg.items() if k not in ("kind", "name")}
    fields = {"cycle_time", "up", "across", "down", "dwell", "z"}
    extra = sorted(set(kw) - fields)
    if extra:
        raise PathError(f"{source}: unknown key {extra[0]!r} of a pick cycle (expected {', '.join(sorted(fields))})")
    return PickCycle(**kw)
