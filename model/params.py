"""Physical parameters of the 3-DOF Delta robot (paper Sec. 4; docs/model.md)."""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError, did_you_mean

ALPHA = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)  # rad, arm directions (fixed)
FRICTION = ("viscous", "coulomb")  # the per-joint friction fields of DeltaParams


def _per_joint(v: Any, name: str) -> tuple[float, float, float]:
    """A friction value as three non-negative floats (one number: all three joints)."""
    vals = list(v) if isinstance(v, (list, tuple)) else [v] * 3
    if len(vals) != 3:
        raise ParamsError(f"{name}: expected one number or three (one per joint), got {v!r}")
    out = []
    for x in vals:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ParamsError(f"{name}: expected a number >= 0 per joint, got {v!r}")
        try:
            x = float(x)
        except OverflowError:
            x = math.inf
        if not (math.isfinite(x) and x >= 0):
            raise ParamsError(f"{name}: expected a finite number >= 0 per joint, got {v!r}")
        out.append(x + 0.0)
    return tuple(out)


class ParamsError(InputError):
    """A parameter set that is not physical; the message names the field."""


@dataclass(frozen=True)
class DeltaParams:
    """Physical parameters of the robot, the paper's values by default (docs/model.md, "Parameters").

    The forearm pair mass m2 is lumped as m_b = m2 / 2 at B_i (into the arm
    inertia) and at E_i (into the platform), as in the paper.

    Parameters
    ----------
    g : float, optional
        Gravity, m/s^2.
    m1 : float, optional
        Upper arm mass, kg (centre of mass at L1/2).
    m2 : float, optional
        Forearm pair mass, kg.
    mp : float, optional
        Platform mass, kg.
    R : float, optional
        Base radius, m.
    r : float, optional
        Platform radius, m.
    L1 : float, optional
        Upper arm length, m.
    L2 : float, optional
        Forearm length, m.
    I_ly : float or None, optional
        Arm inertia about its hinge, kg m^2; None: a uniform rod about its end, m1 L1^2 / 3 (not in the paper).
    m_load : float, optional
        Payload on the platform, kg.
    viscous, coulomb : float or tuple of 3 floats, optional
        Joint friction of the plant, per joint or one value for all three: viscous N m s/rad and Coulomb N m
        (smoothed as coulomb tanh(theta' / coulomb_eps), `Drive.coulomb_eps`). A drive that sets its own friction
        (`Drive.viscous`, `Drive.coulomb`, the `--viscous` and `--coulomb` flags) replaces these. The control laws
        model no friction.

    Raises
    ------
    ParamsError
        If a value is not a finite number, a length or mass is not positive, m_load < 0, R <= r, or
        L2 <= R - r (the robot cannot be assembled).
    """

    g: float = 9.81  # m/s^2
    m1: float = 0.416  # kg, upper arm, centre of mass at L1/2
    m2: float = 0.39  # kg, forearm pair
    mp: float = 0.3  # kg, platform
    R: float = 0.266  # m, base radius
    r: float = 0.04  # m, platform radius
    L1: float = 0.3  # m, upper arm
    L2: float = 0.8  # m, forearm
    I_ly: float | None = None  # kg m^2, arm inertia about its axis; None: m1 L1^2 / 3
    m_load: float = 0.0  # kg, payload on the platform
    viscous: float | tuple[float, float, float] = 0.0  # N m s/rad per joint (one number: all three)
    coulomb: float | tuple[float, float, float] = 0.0  # N m per joint (one number: all three)

    def __post_init__(self) -> None:
        for name in FRICTION:
            object.__setattr__(self, name, _per_joint(getattr(self, name), name))
        for f in fields(self):
            v = getattr(self, f.name)
            if (f.name == "I_ly" and v is None) or f.name in FRICTION:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ParamsError(f"{f.name}: expected a number, got {v!r}")
            try:
                v = float(v)
            except OverflowError:  # an int beyond a float (a 400-digit YAML number)
                v = math.inf
            if not math.isfinite(v):
                raise ParamsError(f"{f.name}: expected a finite number, got {getattr(self, f.name)!r}")
            object.__setattr__(self, f.name, v)
        for name in ("g", "m1", "m2", "mp", "R", "r", "L1", "L2"):
            if getattr(self, name) <= 0.0:
                raise ParamsError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if self.m_load < 0.0:
            raise ParamsError(f"m_load: must be >= 0, got {self.m_load!r}")
        if self.I_ly is None:
            object.__setattr__(self, "I_ly", self.m1 * self.L1**2 / 3.0)
        elif self.I_ly <= 0.0:
            raise ParamsError(f"I_ly: must be > 0, got {self.I_ly!r}")
        if self.R <= self.r:
            raise ParamsError(f"R: base radius must exceed platform radius r={self.r}, got R={self.R}")
        # With |theta| < pi/2 the elbow B_i lies between R - r and R - r + L1 from
        # the axis (in the reduced geometry); the forearm must reach past R - r.
        if self.L2 <= self.R - self.r:
            raise ParamsError(
                f"L2: geometry cannot be assembled, forearm L2={self.L2} must exceed R - r = {self.R - self.r}"
            )

    # Derived quantities used by the model (all SI).
    @property
    def m_b(self) -> float:
        """kg, forearm mass lumped at each of B_i and E_i."""
        return 0.5 * self.m2

    @property
    def arm_inertia(self) -> float:
        """kg m^2, I_ly + m_b L1^2: one diagonal entry of M for theta."""
        return float(self.I_ly) + self.m_b * self.L1**2

    @property
    def platform_mass(self) -> float:
        """kg, mp + 3 m_b + m_load: one diagonal entry of M for p."""
        return self.mp + 3.0 * self.m_b + self.m_load

    @property
    def arm_gravity(self) -> float:
        """N m, g L1 (m1/2 + m_b): amplitude of the arm gravity torque."""
        return self.g * self.L1 * (0.5 * self.m1 + self.m_b)

    def to_dict(self) -> dict[str, float | list[float]]:
        """The parameters as a plain mapping.

        Returns
        -------
        dict
            Field name -> value in SI units, I_ly resolved; the friction as one number when the three joints
            share it, else a list of three.
        """
        out: dict[str, float | list[float]] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = (float(v[0]) if len(set(v)) == 1 else [float(x) for x in v]) if f.name in FRICTION \
                else float(v)
        return out

    @classmethod
    def from_dict(cls, data: Any, source: str = "parameters") -> DeltaParams:
        """Parameters from a mapping of field names to numbers; missing fields keep their defaults.

        Parameters
        ----------
        data : dict or None
            Field name -> value in SI units; None: all defaults.
        source : str, optional
            What the data came from, for the messages.

        Returns
        -------
        DeltaParams

        Raises
        ------
        ParamsError
            If `data` is not a mapping, names an unknown field, or holds a value the constructor refuses.
        """
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ParamsError(f"{source}: expected a mapping of parameter names to numbers")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(map(str, data)) - known)
        if unknown:
            name = unknown[0] if unknown[0].isidentifier() else repr(unknown[0])  # a key with a line break: one line
            raise ParamsError(f"{name}: unknown parameter in {source}{did_you_mean(unknown[0], known)} "
                              f"(known: {', '.join(sorted(known))})")
        return cls(**data)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> DeltaParams:
        """Parameters from a YAML file of field names to numbers (see `from_dict`).

        Parameters
        ----------
        path : str or os.PathLike
            The file.

        Returns
        -------
        DeltaParams

        Raises
        ------
        ParamsError
            If the file cannot be read, is not valid YAML, or its content is refused by `from_dict`.
        """
        return cls.from_dict(read_yaml(path, ParamsError), source=str(path))

    def to_yaml(self, path: str | os.PathLike[str]) -> None:
        """Write `to_dict` as YAML, atomically (no half-written file).

        Parameters
        ----------
        path : str or os.PathLike
            The file; its folder is created if missing.
        """
        write_text_atomic(Path(path), yaml.safe_dump(self.to_dict(), sort_keys=False))

    def replace(self, **changes: float) -> DeltaParams:
        """A copy with some fields changed.

        Parameters
        ----------
        **changes : float
            Field name -> new value.

        Returns
        -------
        DeltaParams

        Raises
        ------
        ParamsError
            If a new value is refused by the constructor.
        """
        return dataclasses.replace(self, **changes)


def read_yaml(path: str | os.PathLike[str], error: type[ValueError]) -> Any:
    """Parse a YAML file.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    error : type of ValueError
        The exception to raise on failure.

    Returns
    -------
    object
        The parsed content (None for an empty file).

    Raises
    ------
    ValueError
        `error`, with a one-line message naming the file, if it cannot be read or is not valid YAML.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
    except ValueError:  # a NUL byte or a lone surrogate in the name: no file has it
        raise error(f"{os.fspath(path)!r}: cannot read (not a valid file name)") from None
    try:
        return yaml.safe_load(text)
    except Exception as exc:  # YAMLError, and the plain errors of PyYAML's constructors ('!!int ""', 2001-13-01, depth)
        raise error(f"{path}: not valid YAML ({exc.__class__.__name__})") from None


def new_file_mode() -> int:
    """The mode a plain open() would give a new file under the current umask.

    Returns
    -------
    int
        0o666 without the umask's bits (0o644 under 022).
    """
    mask = os.umask(0)  # the only portable way to read it
    os.umask(mask)
    return 0o666 & ~mask


def write_text_atomic(path: Path, text: str) -> None:
    """Write a text file via a temporary file in the same folder, then rename: no half-written file.

    Parameters
    ----------
    path : pathlib.Path
        The file; its folder is created if missing. It gets the mode a plain open() would give it.
    text : str
        The content.

    Raises
    ------
    OSError
        If the folder or the file cannot be written; the temporary file is removed.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, new_file_mode())  # mkstemp makes it 0600
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
