"""Open-loop IDAS runs of either formulation, watching for singular poses."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pandas as pd

from .dae import Formulation, IntegratorOptions, make_integrator
from .errors import check_horizon
from .robot import SINGULAR_COND


class SingularPoseError(RuntimeError):
    """The run reached a pose where Phi_P is (nearly) singular.

    Parameters
    ----------
    t : float
        Time, s.
    theta : numpy.ndarray
        Joint angles (3,), rad.
    p : numpy.ndarray
        Platform position (3,), m.
    measure : float
        cond(Phi_P) there, above `SINGULAR_COND`.
    """

    def __init__(self, t: float, theta: np.ndarray, p: np.ndarray, measure: float) -> None:
        self.t, self.theta, self.p, self.measure = float(t), np.asarray(theta), np.asarray(p), float(measure)
        th = ", ".join(f"{v:.4f}" for v in self.theta)
        pp = ", ".join(f"{v:.4f}" for v in self.p)
        super().__init__(
            f"singular pose at t = {self.t:.4f} s: theta = ({th}) rad, p = ({pp}) m, "
            f"cond(Phi_P) = {self.measure:.3g} > {SINGULAR_COND:.3g}"
        )


class IntegrationError(RuntimeError):
    """IDAS failed on an open-loop run; the message names the interval."""


@dataclass
class OpenLoopResult:
    """An open-loop run on its output grid.

    Parameters
    ----------
    t : numpy.ndarray
        Grid (N,), s.
    theta, dtheta : numpy.ndarray
        Joint angles and velocities (N, 3), rad and rad/s.
    p, dp : numpy.ndarray
        Platform position and velocity (N, 3), m and m/s.
    constraint : numpy.ndarray
        The constraint f(theta, p) (N, 3), m^2: its size measures drift.
    measure : numpy.ndarray
        cond(Phi_P) (N,).
    """

    t: np.ndarray
    theta: np.ndarray
    dtheta: np.ndarray
    p: np.ndarray
    dp: np.ndarray
    constraint: np.ndarray  # (N,3) m^2, |f| measures drift
    measure: np.ndarray  # (N,) cond(Phi_P)

    def to_pandas(self) -> pd.DataFrame:
        """The run as a table.

        Returns
        -------
        pandas.DataFrame
            t, theta1..3, dtheta1..3, p1..3, dp1..3, constraint1..3 and cond_phi_p, SI units.
        """
        cols = {"t": self.t}
        for name in ("theta", "dtheta", "p", "dp", "constraint"):
            arr = getattr(self, name)
            for j in range(3):
                cols[f"{name}{j + 1}"] = arr[:, j]
        cols["cond_phi_p"] = self.measure
        return pd.DataFrame(cols)


def simulate_open_loop(
    form: Formulation,
    theta0: np.ndarray,
    dtheta0: np.ndarray,
    duration: float,
    dt: float = 1e-3,
    tau: ca.Function | None = None,
    d: ca.Function | None = None,
    options: IntegratorOptions | None = None,
    chunk: int = 20,
    watch: bool = True,
) -> OpenLoopResult:
    """Integrate one formulation from consistent initial values on the grid 0:dt:duration.

    The grid is integrated in chunks of `chunk` intervals so that the singularity measure is
    checked as the run goes and the run stops with SingularPoseError instead of an IDAS trace.

    Parameters
    ----------
    form : Formulation
        The plant model (model/dae.py).
    theta0, dtheta0 : numpy.ndarray
        Initial joint angles (3,), rad, and velocities (3,), rad/s.
    duration : float
        s.
    dt : float, optional
        Output step, s.
    tau, d : casadi.Function or None, optional
        t -> (3,) N m, joint torque and disturbance; None: zero.
    options : IntegratorOptions or None, optional
        None: the defaults without JIT.
    chunk : int, optional
        Output intervals per integrator call.
    watch : bool, optional
        Check cond(Phi_P) at every output point.

    Returns
    -------
    OpenLoopResult

    Raises
    ------
    InputError
        If duration or dt is not valid (`check_horizon`).
    SingularPoseError
        If cond(Phi_P) exceeds `SINGULAR_COND` at an output point (each one with `watch`; the last one
        reached when IDAS fails).
    IntegrationError
        If IDAS fails elsewhere.
    """
    check_horizon(duration, dt)
    options = options or IntegratorOptions(jit=False)  # one-off runs: compiling would not pay
    n = int(round(duration / dt))
    chunk = max(1, min(chunk, n))
    t = ca.SX.sym("t")
    t_off = ca.SX.sym("t_off")
    x = ca.SX.sym("x", form.nx)
    z = ca.SX.sym("z", form.nz)
    t_abs = t + t_off
    tau_e = tau(t_abs) if tau is not None else ca.DM.zeros(3)
    d_e = d(t_abs) if d is not None else ca.DM.zeros(3)
    ode, alg = form.dae(x, z, tau_e, d_e)
    dae = {"t": t, "x": x, "z": z, "p": t_off, "ode": ode, "alg": alg}
    grid = np.arange(1, chunk + 1) * dt
    F = make_integrator("open_loop", dae, list(grid), options)
    rest = n % chunk  # the last chunk stops at the horizon: a failure past it must not abort a valid run
    F_last = make_integrator("open_loop_last", dae, list(grid[:rest]), options) if rest else F

    t0v = 0.0
    tau0 = np.asarray(tau(0.0)).ravel() if tau is not None else None
    d0 = np.asarray(d(0.0)).ravel() if d is not None else None
    xk, zk = form.initial(theta0, dtheta0, tau0, d0)
    xs, zs, ts = [xk], [zk], [0.0]
    done = 0
    while done < n:
        take = min(chunk, n - done)
        try:
            out = (F if take == chunk else F_last)(x0=xk, z0=zk, p=t0v)
        except RuntimeError as exc:
            _raise_if_singular(form, ts[-1], xs[-1], zs[-1])
            raise IntegrationError(f"IDAS failed between t = {t0v:.4f} s and {t0v + take * dt:.4f} s: {exc}") from None
        X = np.asarray(out["xf"]).T
        Z = np.asarray(out["zf"]).T
        for k in range(take):
            xs.append(X[k])
            zs.append(Z[k])
            ts.append(t0v + grid[k])
            if watch:
                _raise_if_singular(form, ts[-1], xs[-1], zs[-1])
        xk, zk = X[take - 1], Z[take - 1]
        t0v += chunk * dt
        done += take
    return _collect(form, np.array(ts), np.array(xs), np.array(zs))


def _raise_if_singular(form: Formulation, tk: float, xk, zk) -> None:
    th = np.asarray(xk)[form.i_theta]
    p = np.asarray(form.platform(np.asarray(xk), np.asarray(zk))).ravel()
    m = form.robot.singularity_measure(th, p)
    if not m <= SINGULAR_COND:
        raise SingularPoseError(tk, th, p, m)


def _collect(form: Formulation, t: np.ndarray, X: np.ndarray, Z: np.ndarray) -> OpenLoopResult:
    robot = form.robot
    theta, dtheta = X[:, form.i_theta], X[:, form.i_dtheta]
    p = np.array([np.asarray(form.platform(X[k], Z[k])).ravel() for k in range(len(t))])
    dp = np.empty_like(p)
    fc = np.empty_like(p)
    meas = np.empty(len(t))
    for k in range(len(t)):
        J = np.asarray(robot.reduced(theta[k], dtheta[k], p[k])[3])
        dp[k] = X[k, 9:12] if form.nx == 12 else J @ dtheta[k]
        fc[k] = np.asarray(robot.constraint(theta[k], p[k])).ravel()
        meas[k] = robot.singularity_measure(theta[k], p[k])
    return OpenLoopResult(t, theta, dtheta, p, dp, fc, meas)
