"""Kinematics and the reduced dynamic terms of the Delta robot as CasADi Functions.

`DeltaRobot(params)` builds the SX graph once; the named Functions are frozen
attributes, and the numpy methods are thin conveniences on top of them.
Conventions (docs/model.md): theta_i > 0 lowers arm i, the platform is below
the base (z < 0), the working branch is |theta_i| < pi/2.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .errors import InputError
from .params import ALPHA, DeltaParams

# cond(Phi_P) above this marks a singular pose (docs/model.md, "The singular pose")
SINGULAR_COND = 5.0e3


class UnreachableError(InputError):
    """A platform point outside the workspace; names the point and the arm."""




class DeltaRobot:
    """CasADi model of one Delta robot: kinematics and reduced dynamics as SX Functions.

    Units: theta rad, dtheta rad/s, p m, dp m/s, torques N m.

    Parameters
    ----------
    params : DeltaParams or None, optional
        The physical parameters; None: the paper's.

    Attributes
    ----------
    constraint : casadi.Function
        (theta[3], p[3]) -> f[3], the closure constraint of eq. (2), m^2.
    phi_a, phi_p : casadi.Function
        (theta, p) -> [3x3], df/dtheta (m^2/rad) and df/dp (m), by AD.
    ik : casadi.Function
        p[3] -> theta[3], disc[3]: closed form on the working branch; disc < 0 means unreachable.
    fk : casadi.Function
        theta[3] -> p[3]: the closed-form three-sphere intersection, the root below the base.
    reduced : casadi.Function
        (theta, dtheta, p) -> Mbar[3x3] kg m^2, cbar[3] N m, gbar[3] N m, J[3x3] m/rad, with
        Mbar theta'' + cbar + gbar + d = tau, p' = J theta' and cbar = Cbar theta'.
    reduced_phys : casadi.Function
        (theta, dtheta, p, phys[3]) -> the same, with the masses as inputs (see `phys_vector`).
    energy : casadi.Function
        (theta, dtheta, p, dp) -> E, J.
    """

    def __init__(self, params: DeltaParams | None = None) -> None:
        self.params = params if params is not None else DeltaParams()
        P = self.params
        theta = ca.SX.sym("theta", 3)
        dtheta = ca.SX.sym("dtheta", 3)
        p = ca.SX.sym("p", 3)
        dp = ca.SX.sym("dp", 3)
        rr = P.R - P.r

        f = ca.vertcat(*[self._f_arm(i, theta[i], p, rr) for i in range(3)])
        phi_a = ca.jacobian(f, theta)
        phi_p = ca.jacobian(f, p)
        self.constraint = ca.Function("constraint", [theta, p], [f], ["theta", "p"], ["f"])
        self.phi_a = ca.Function("phi_a", [theta, p], [phi_a], ["theta", "p"], ["phi_a"])
        self.phi_p = ca.Function("phi_p", [theta, p], [phi_p], ["theta", "p"], ["phi_p"])

        th_ik, disc = self._ik_expr(p, rr)
        self.ik = ca.Function("ik", [p], [th_ik, disc], ["p"], ["theta", "disc"])
        self.fk = ca.Function("fk", [theta], [self._fk_expr(theta, rr)], ["theta"], ["p"])

        # Reduced terms (eqs. 14-22): s' = R theta', R = [I; J], J = -Phi_P^-1 Phi_a.
        J = -ca.solve(phi_p, phi_a)
        s = ca.vertcat(theta, p)
        sdot = ca.vertcat(dtheta, J @ dtheta)
        # Phi s'' + (d/dt Phi) s' = 0  =>  p'' = J theta'' + Jdot theta'.
        # (d/dt Phi) s' is the Hessian of f along s', with s' held independent of s.
        v = ca.SX.sym("v", 6)
        phidot_v = ca.jtimes(ca.jacobian(f, s) @ v, s, v)
        phidot_sdot = ca.substitute(phidot_v, v, sdot)
        jdot_dtheta = -ca.solve(phi_p, phidot_sdot)
        # The masses enter linearly; `reduced_phys` takes them as inputs so that a plant's
        # payload or mass mismatch is a parameter, not a rebuild.
        phys = ca.SX.sym("phys", 3)  # [arm inertia kg m^2, platform mass kg, arm gravity N m]
        m_a, m_p, k_g = phys[0], phys[1], phys[2]
        mbar = m_a * ca.SX.eye(3) + m_p * (J.T @ J)
        cbar = m_p * (J.T @ jdot_dtheta)
        gbar = -k_g * ca.cos(theta) + J.T @ ca.vertcat(0.0, 0.0, m_p * P.g)
        self.reduced_phys = ca.Function(
            "reduced_phys", [theta, dtheta, p, phys], [mbar, cbar, gbar, J],
            ["theta", "dtheta", "p", "phys"], ["Mbar", "cbar", "gbar", "J"],
        )
        outs = self.reduced_phys(theta, dtheta, p, self.phys_vector())
        self.reduced = ca.Function(
            "reduced", [theta, dtheta, p], list(outs), ["theta", "dtheta", "p"], ["Mbar", "cbar", "gbar", "J"],
        )
        m_a, m_p = P.arm_inertia, P.platform_mass
        energy = (
            0.5 * m_a * ca.sumsqr(dtheta) + 0.5 * m_p * ca.sumsqr(dp)
            - P.arm_gravity * ca.sum1(ca.sin(theta)) + m_p * P.g * p[2]
        )
        self.energy = ca.Function("energy", [theta, dtheta, p, dp], [energy], ["theta", "dtheta", "p", "dp"], ["E"])

    def phys_vector(self, m_load: float | None = None, m1: float = 1.0, m_b: float = 1.0,
                    I_ly: float = 1.0) -> np.ndarray:
        """The mass input of `reduced_phys` for these parameters, a payload and mass mismatch factors.

        Parameters
        ----------
        m_load : float or None, optional
            Payload, kg; replaces params.m_load (None: keep it).
        m1, m_b, I_ly : float, optional
            Factors on the upper arm mass, the lumped forearm mass and the arm inertia (1: nominal).

        Returns
        -------
        numpy.ndarray
            (3,): arm inertia kg m^2, platform mass kg, arm gravity amplitude N m.
        """
        P = self.params
        mb = P.m_b * m_b
        load = P.m_load if m_load is None else m_load
        return np.array([
            float(P.I_ly) * I_ly + mb * P.L1**2,
            P.mp + 3.0 * mb + load,
            P.g * P.L1 * (0.5 * P.m1 * m1 + mb),
        ])

    # ------------------------------------------------------------------ graph
    def _f_arm(self, i: int, th: ca.SX, p: ca.SX, rr: float) -> ca.SX:
        L1, L2 = self.params.L1, self.params.L2
        ca_, sa = math.cos(ALPHA[i]), math.sin(ALPHA[i])
        return (
            L2**2
            - (ca_ * rr + L1 * ca_ * ca.cos(th) - p[0]) ** 2
            - (sa * rr + L1 * sa * ca.cos(th) - p[1]) ** 2
            - (L1 * ca.sin(th) + p[2]) ** 2
        )

    def _ik_expr(self, p: ca.SX, rr: float) -> tuple[ca.SX, ca.SX]:
        """A cos(theta) + B sin(theta) = C per arm, solved with the conjugate half-angle root.

        t = tan(theta/2) = (C - A) / (B - sqrt(A^2 + B^2 - C^2)). The textbook form
        (B + sqrt(.)) / (C + A) cancels catastrophically where C + A -> 0 (arm 1 at
        the start of the figure eight); here B = 2 L1 z < 0, so B - sqrt(.) <= B
        stays well away from zero.
        """
        L1, L2 = self.params.L1, self.params.L2
        th, disc = [], []
        for i in range(3):
            ca_, sa = math.cos(ALPHA[i]), math.sin(ALPHA[i])
            u = ca_ * p[0] + sa * p[1]
            v = -sa * p[0] + ca_ * p[1]
            a = rr - u
            A = 2.0 * a * L1
            B = 2.0 * p[2] * L1
            C = L2**2 - L1**2 - a**2 - v**2 - p[2] ** 2
            D = A**2 + B**2 - C**2
            disc.append(D)
            th.append(2.0 * ca.atan((C - A) / (B - ca.sqrt(ca.fmax(D, 0.0)))))
        return ca.vertcat(*th), ca.vertcat(*disc)

    def _fk_expr(self, theta: ca.SX, rr: float) -> ca.SX:
        """Intersection of the three spheres |p - c_i| = L2, the root below the base."""
        L1, L2 = self.params.L1, self.params.L2
        c = [
            ca.vertcat(
                (rr + L1 * ca.cos(theta[i])) * math.cos(ALPHA[i]),
                (rr + L1 * ca.cos(theta[i])) * math.sin(ALPHA[i]),
                -L1 * ca.sin(theta[i]),
            )
            for i in range(3)
        ]
        d21, d31 = c[1] - c[0], c[2] - c[0]
        d = ca.norm_2(d21)
        ex = d21 / d
        i_ = ca.dot(ex, d31)
        ey_raw = d31 - i_ * ex
        j_ = ca.norm_2(ey_raw)
        ey = ey_raw / j_
        ez = ca.cross(ex, ey)
        x = d / 2.0  # equal radii
        y = (i_**2 + j_**2) / (2.0 * j_) - i_ * x / j_
        h = ca.sqrt(ca.fmax(L2**2 - x**2 - y**2, 0.0))
        # ez is close to vertical for any assembly; take the lower root.
        sgn = ca.if_else(ez[2] > 0, -1.0, 1.0)
        return c[0] + x * ex + y * ey + sgn * h * ez

    # ------------------------------------------------------------------ numpy
    def inverse_kinematics(self, p: np.ndarray) -> np.ndarray:
        """Joint angles on the working branch for a platform position.

        Parameters
        ----------
        p : array_like
            Platform position (3,), m.

        Returns
        -------
        numpy.ndarray
            theta (3,), rad, each in (-pi/2, pi/2).

        Raises
        ------
        UnreachableError
            If p is not below the base, out of a forearm's reach, or off the working branch |theta| < pi/2.
        """
        p = np.asarray(p, dtype=float).reshape(3)
        th, disc = self.ik(p)
        disc = np.asarray(disc).ravel()
        th = np.asarray(th).ravel()
        where = f"platform point ({p[0]:.6g}, {p[1]:.6g}, {p[2]:.6g}) m"
        for i in range(3):
            if p[2] >= 0.0:
                raise UnreachableError(f"{where} is unreachable for arm {i + 1} (the platform must be below the base)")
            if not disc[i] >= 0.0:
                raise UnreachableError(f"{where} is unreachable for arm {i + 1} (out of the forearm's reach)")
            if not abs(th[i]) < 0.5 * math.pi:
                raise UnreachableError(
                    f"{where} is unreachable for arm {i + 1} on the working branch |theta| < pi/2 "
                    f"(needs theta = {th[i]:.4f} rad)"
                )
        return th

    def forward_kinematics(self, theta: np.ndarray, polish: bool = True) -> np.ndarray:
        """Platform position for joint angles: the root below the base.

        Parameters
        ----------
        theta : array_like
            Joint angles (3,), rad.
        polish : bool, optional
            Refine the closed form by up to three Newton steps on the constraint (to machine precision).

        Returns
        -------
        numpy.ndarray
            p (3,), m.
        """
        theta = np.asarray(theta, dtype=float).reshape(3)
        p = np.asarray(self.fk(theta)).ravel()
        if polish:
            for _ in range(3):
                f = np.asarray(self.constraint(theta, p)).ravel()
                if np.max(np.abs(f)) < 1e-15:
                    break
                p = p - np.linalg.solve(np.asarray(self.phi_p(theta, p)), f)
        return p

    def singularity_measure(self, theta: np.ndarray, p: np.ndarray) -> float:
        """The condition number of Phi_P; above `SINGULAR_COND` the pose counts as singular.

        Parameters
        ----------
        theta : array_like
            Joint angles (3,), rad.
        p : array_like
            Platform position (3,), m.

        Returns
        -------
        float
            cond(Phi_P), dimensionless.
        """
        return float(np.linalg.cond(np.asarray(self.phi_p(np.asarray(theta).ravel(), np.asarray(p).ravel()))))
