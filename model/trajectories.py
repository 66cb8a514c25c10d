"""Reference trajectories: platform paths p_d(t) and joint references by exact AD."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .errors import InputError
from .motion import CHECK_RATE, PathError, PickCycle, TablePath, path_from_config
from .robot import SINGULAR_COND, DeltaRobot, UnreachableError


def _figure8(t: ca.SX) -> ca.SX:
    """Paper Sec. 4: period pi s."""
    return ca.vertcat(0.1 + 0.2 * ca.cos(2 * t), 0.1 + 0.2 * ca.cos(2 * t) * ca.sin(2 * t), -0.7)


def _circle(t: ca.SX) -> ca.SX:
    """A 0.15 m circle about the axis at z = -0.7 m, period pi s."""
    return ca.vertcat(0.15 * ca.cos(2 * t), 0.15 * ca.sin(2 * t), -0.7)


TRAJECTORIES: dict[str, Callable[[ca.SX], ca.SX]] = {"figure8": _figure8, "circle": _circle}
DEFAULT_TRAJECTORY = "figure8"  # the paper's path: every command's and setting's default
HOME = np.array([0.0, 0.0, -0.7])  # m, start pose (docs/conventions.md)
PICK = "pick"  # the standard pick-and-place cycle (model.motion.PickCycle)
TRAJECTORY_CHOICES = (*TRAJECTORIES, PICK)  # the names; a CSV file's path is taken too
#: What a loop's trajectory is: a name of TRAJECTORIES, or a path of the user's motion.
Trajectory = str | TablePath | PickCycle


def check_trajectory(name: Trajectory) -> Trajectory:
    """Check a trajectory: a name of `TRAJECTORIES`, or a `TablePath` or `PickCycle`.

    Parameters
    ----------
    name : str, TablePath or PickCycle
        The trajectory.

    Returns
    -------
    str, TablePath or PickCycle
        The same.

    Raises
    ------
    InputError
        If the name is unknown.
    """
    if isinstance(name, TablePath | PickCycle):
        return name
    if not isinstance(name, str) or name not in TRAJECTORIES:
        raise InputError(f"trajectory: unknown {name!r}, expected one of {', '.join(TRAJECTORIES)}, a pick cycle "
                         "or a table path")
    return name


def resolve_trajectory(value: Any, source: str = "trajectory", **pick: Any) -> Trajectory:
    """What a user or a record names as the trajectory, as a loop takes it.

    Parameters
    ----------
    value : str, os.PathLike, mapping, TablePath or PickCycle
        A name of `TRAJECTORIES`; `'pick'` (a `PickCycle` with the fields in `pick`); the path of a
        `t,x,y,z` CSV file (read now: the path's rows are what is kept); a mapping recorded by a path's
        `config()` (a study's config, a YAML's `tuned.trajectory`); or a path object itself.
    source : str, optional
        The field or flag messages name.
    **pick
        PickCycle fields (cycle_time, up, across, down, dwell, z) for `'pick'`; None values are left out.

    Returns
    -------
    str, TablePath or PickCycle

    Raises
    ------
    PathError
        An unknown name, a file that cannot be read or checked, a bad record or pick field.
    """
    pick = {k: v for k, v in pick.items() if v is not None}
    if isinstance(value, PickCycle) and pick:
        return value.replace(**pick)
    if pick and value != PICK:
        raise PathError(f"{', '.join(sorted(pick))}: only for the pick cycle (trajectory {PICK!r}), "
                        f"got trajectory {str(value)!r}")
    if isinstance(value, TablePath | PickCycle):
        return value
    if isinstance(value, dict):
        return path_from_config(value, source)
    if isinstance(value, os.PathLike) or (isinstance(value, str) and value not in TRAJECTORY_CHOICES):
        text = os.fspath(value)
        if text.lower().endswith(".csv") or os.sep in text or Path(text).exists():
            return TablePath.from_csv(text)
        raise PathError(f"{source}: unknown {text!r}, expected one of {', '.join(TRAJECTORY_CHOICES)} or a .csv file")
    if value == PICK:
        return PickCycle(**pick)
    return check_trajectory(value)


def trajectory_config(value: Trajectory) -> str | dict:
    """How a study's config and a YAML record a trajectory: a name as itself, a path by `config()`."""
    return value.config() if isinstance(value, TablePath | PickCycle) else value


def trajectory_label(value: Trajectory) -> str:
    """A short name: the name itself, `pick0.6` for a pick cycle, `csv-<hash>` for a table path."""
    return str(value)


@dataclass(frozen=True)
class Reference:
    """A reference trajectory as CasADi Functions of scalar t (s); derivatives are exact (AD in t).

    Parameters
    ----------
    name : str
        The path's name (with `+softT` for a soft start of T s).
    cartesian : casadi.Function
        t -> p, dp, ddp (3,) each: m, m/s, m/s^2.
    joint : casadi.Function
        t -> theta, dtheta, ddtheta (3,) each: rad, rad/s, rad/s^2.
    """

    name: str
    cartesian: ca.Function
    joint: ca.Function

    def check_reachable(self, robot: DeltaRobot, duration: float, samples_per_s: int = 200) -> None:
        """Check that the path stays in the workspace, on an even grid of [0, duration].

        Parameters
        ----------
        robot : DeltaRobot
            The robot whose inverse kinematics is checked.
        duration : float
            s.
        samples_per_s : int, optional
            Grid points per second.

        Raises
        ------
        UnreachableError
            At the first grid point off the workspace, naming the time.
        """
        ts = np.linspace(0.0, duration, max(2, int(duration * samples_per_s) + 1))
        P = np.asarray(self.cartesian.map(len(ts))(ts)[0]).T
        check_points(robot, ts, P, f"trajectory {self.name!r}", singular=False)


def check_points(robot: DeltaRobot, ts: np.ndarray, P: np.ndarray, what: str, singular: bool = True,
                 rows: np.ndarray | None = None) -> None:
    """Check platform points P (N, 3) at times ts (N,) against the workspace (the working branch) and, with
    `singular`, the singularity threshold `SINGULAR_COND`; the first bad point raises, naming its time (and
    its row, or the rows it lies between, where `rows` gives their times and their first line number)."""
    th, disc = (np.asarray(v).T for v in robot.ik.map(len(ts))(P.T))
    bad = (P[:, 2] >= 0) | ~(disc >= 0).all(axis=1) | ~(np.abs(th) < 0.5 * np.pi).all(axis=1)
    cond = np.full(len(ts), np.nan)
    if singular:
        phi = robot.phi_p.map(len(ts))(th.T, P.T)
        mats = np.asarray(phi).reshape(3, len(ts), 3).transpose(1, 0, 2)
        with np.errstate(all="ignore"):
            cond = np.where(bad, np.nan, np.linalg.cond(np.where(bad[:, None, None], np.eye(3), mats)))
        bad = bad | ~(cond <= SINGULAR_COND) & ~bad
    hits = np.flatnonzero(bad)
    if not hits.size:
        return
    i = hits[0]
    where = f"t = {ts[i]:.4f} s"
    if rows is not None:
        times, first = rows
        k = int(np.searchsorted(times, ts[i], side="left"))
        if k < len(times) and abs(times[k] - ts[i]) <= 1e-12:
            where = f"row {k + first} ({where})"
        elif 0 < k < len(times):
            where += f", between rows {k - 1 + first} and {k + first}"
        else:
            where += ", after the last row"
    if not (P[i, 2] >= 0 or not (disc[i] >= 0).all() or not (np.abs(th[i]) < 0.5 * np.pi).all()):
        raise UnreachableError(f"{what}: {where}: near-singular pose at ({P[i, 0]:.6g}, {P[i, 1]:.6g}, "
                               f"{P[i, 2]:.6g}) m (cond(Phi_P) = {cond[i]:.3g} > {SINGULAR_COND:.3g})")
    try:
        robot.inverse_kinematics(P[i])
    except UnreachableError as exc:
        raise UnreachableError(f"{what}: {where}: {exc}") from None
    raise UnreachableError(f"{what}: {where}: unreachable")  # pragma: no cover (the vector and scalar IK agree)


def check_path(path: Trajectory, robot: DeltaRobot, duration: float, what: str = "trajectory") -> None:
    """Check a user's path (a TablePath or PickCycle) against the workspace and the singularity threshold on a
    `CHECK_RATE` grid over [0, duration] (a table path: over its rows, each row included, then its hold).

    Raises
    ------
    UnreachableError
        At the first bad point, naming the row (a table path) or the time, and the reason.
    """
    if isinstance(path, TablePath):
        a = path.array
        end = a[-1, 0]
        ts = np.union1d(np.linspace(0.0, end, max(2, int(np.ceil(end * CHECK_RATE)) + 1)), a[:, 0])
        check_points(robot, ts, path.sample(ts), f"{what} {path.source or path.name}",
                     rows=(a[:, 0], 2 if path.source.lower().endswith(".csv") else 1))
    elif isinstance(path, PickCycle):
        T = min(duration, path.lead_in.duration + path.cycle_time)  # one lead-in and cycle: the rest repeats
        ts = np.linspace(0.0, T, max(2, int(np.ceil(T * CHECK_RATE)) + 1))
        check_points(robot, ts, path.sample(ts), f"{what} {path.name}")


def soft_start_path(path: Callable[[ca.SX], ca.SX], T: float) -> Callable[[ca.SX], ca.SX]:
    """A path that starts at home at rest and joins `path` smoothly.

    A quintic from `HOME` at rest meets the path's position, velocity and acceleration at t = T (C2);
    after T the path follows, shifted by T.

    Parameters
    ----------
    path : callable
        casadi.SX t -> p (3,), m.
    T : float
        Duration of the approach, s.

    Returns
    -------
    callable
        casadi.SX t -> p (3,), m.
    """
    tau = ca.SX.sym("tau")
    q = path(tau)
    dq = ca.jacobian(q, tau)
    ddq = ca.jacobian(dq, tau)
    end = ca.Function("end", [tau], [q, dq, ddq])
    p1, v1, a1 = (ca.DM(v) for v in end(0.0))
    p0 = ca.DM(HOME)

    def blended(t: ca.SX) -> ca.SX:
        u = ca.fmin(ca.fmax(t / T, 0.0), 1.0)
        h0 = 1 - 10 * u**3 + 15 * u**4 - 6 * u**5
        h3 = 0.5 * u**3 - u**4 + 0.5 * u**5
        h4 = -4 * u**3 + 7 * u**4 - 3 * u**5
        h5 = 10 * u**3 - 15 * u**4 + 6 * u**5
        approach = h0 * p0 + h3 * a1 * T**2 + h4 * v1 * T + h5 * p1
        return ca.if_else(t < T, approach, path(t - T))

    return blended


def make_reference(name: str, robot: DeltaRobot, soft_start: float | None = None) -> Reference:
    """The reference of a named path on a robot, joint references by its inverse kinematics.

    Parameters
    ----------
    name : str, TablePath or PickCycle
        A key of `TRAJECTORIES`, or a path of the user's motion (`resolve_trajectory`).
    robot : DeltaRobot
        The robot whose `ik` turns the path into joint references.
    soft_start : float or None, optional
        s of quintic approach from home at rest before the path begins (`soft_start_path`); None: none.

    Returns
    -------
    Reference

    Raises
    ------
    InputError
        If the name is unknown or soft_start is not a positive number.
    """
    name = check_trajectory(name)
    path = name.path if isinstance(name, TablePath | PickCycle) else TRAJECTORIES[name]
    name = str(name)
    if soft_start is not None:
        if not (np.isfinite(soft_start) and soft_start > 0):
            raise InputError(f"soft_start: expected a positive time in s, got {soft_start!r}")
        path = soft_start_path(path, float(soft_start))
        name = f"{name}+soft{soft_start:g}"
    t = ca.SX.sym("t")
    p = path(t)
    dp = ca.jacobian(p, t)
    ddp = ca.jacobian(dp, t)
    th = robot.ik(p)[0]
    dth = ca.jacobian(th, t)
    ddth = ca.jacobian(dth, t)
    cart = ca.Function("p_ref", [t], [p, dp, ddp], ["t"], ["p", "dp", "ddp"])
    joint = ca.Function("theta_ref", [t], [th, dth, ddth], ["t"], ["theta", "dtheta", "ddtheta"])
    return Reference(name, cart, joint)
