"""Reference trajectories: platform paths p_d(t) and joint references by exact AD."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import InputError
from .robot import DeltaRobot, UnreachableError


def _figure8(t: ca.SX) -> ca.SX:
    """Paper Sec. 4: period pi s."""
    return ca.vertcat(0.1 + 0.2 * ca.cos(2 * t), 0.1 + 0.2 * ca.cos(2 * t) * ca.sin(2 * t), -0.7)


def _circle(t: ca.SX) -> ca.SX:
    """A 0.15 m circle about the axis at z = -0.7 m, period pi s."""
    return ca.vertcat(0.15 * ca.cos(2 * t), 0.15 * ca.sin(2 * t), -0.7)


TRAJECTORIES: dict[str, Callable[[ca.SX], ca.SX]] = {"figure8": _figure8, "circle": _circle}
DEFAULT_TRAJECTORY = "figure8"  # the paper's path: every command's and setting's default
HOME = np.array([0.0, 0.0, -0.7])  # m, start pose (docs/conventions.md)


def check_trajectory(name: str) -> str:
    """Check a trajectory name.

    Parameters
    ----------
    name : str
        A key of `TRAJECTORIES`.

    Returns
    -------
    str
        The name.

    Raises
    ------
    InputError
        If the name is unknown.
    """
    if name not in TRAJECTORIES:
        raise InputError(f"trajectory: unknown {name!r}, expected one of {', '.join(TRAJECTORIES)}")
    return name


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
        for tk, pk in zip(ts, P):
            try:
                robot.inverse_kinematics(pk)
            except UnreachableError as exc:
                raise UnreachableError(f"trajectory {self.name!r} at t = {tk:.3f} s: {exc}") from None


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
    name : str
        A key of `TRAJECTORIES`.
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
    path = TRAJECTORIES[check_trajectory(name)]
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
