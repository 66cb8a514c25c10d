"""The Delta robot in Pinocchio, with hard forearm constraints (the cross-check's first engine,
studies/crosscheck.py and docs/crosscheck.md). Pinocchio is imported when a model is built, SciPy when it runs."""

from __future__ import annotations

import time

import numpy as np

from model import DeltaParams, DeltaRobot
from studies.baselines.multibody import Run, arm_body, arm_geometry, require

PIN_RTOL = 1e-12  # DOP853 relative tolerance of the hard-constraint engine (atol = rtol / 100)
BAUMGARTE = 40.0  # 1/s, critically damped drift rate of the hard-constraint engine (the workbench's value)


class PinocchioDelta:
    """The Delta robot in Pinocchio, with hard forearm constraints.

    q = (theta (3), p (3)): three revolute joints about v_i at A_i = R u_i (bodies of mass m1 + m_b with the
    centre of mass giving the arm gravity torque (m1/2 + m_b) g L1 cos theta and inertia I_ly + m_b L1^2 about
    the hinge), and a 3-D translation joint carrying mp + 3 m_b + m_load. Frames B_i (L1 u_i on arm i) and E_i
    (r u_i on the platform); the constraints c_i = |E_i - B_i|^2 - L2^2 = 0.
    """

    name = "pinocchio"
    kind = "hard"

    def __init__(self, params: DeltaParams | None = None, baumgarte: float = BAUMGARTE) -> None:
        pin = require("pinocchio")
        self.pin = pin
        self.params = P = params or DeltaParams()
        self.baumgarte = float(baumgarte)
        model = pin.Model()
        model.gravity = pin.Motion(np.array([0.0, 0.0, -P.g]), np.zeros(3))
        mass, com, i_com = arm_body(P)
        self.frames_b, self.frames_e = [], []
        for i in range(3):
            u, v = arm_geometry(i)
            jid = model.addJoint(0, pin.JointModelRevoluteUnaligned(v), pin.SE3(np.eye(3), P.R * u), f"theta{i + 1}")
            model.appendBodyToJoint(jid, pin.Inertia(mass, com * u, i_com * np.eye(3)), pin.SE3.Identity())
            self.frames_b.append(model.addFrame(
                pin.Frame(f"B{i + 1}", jid, pin.SE3(np.eye(3), P.L1 * u), pin.FrameType.OP_FRAME)))
        jp = model.addJoint(0, pin.JointModelTranslation(), pin.SE3.Identity(), "platform")
        # The platform only translates: its rotational inertia never enters; any positive value will do.
        model.appendBodyToJoint(jp, pin.Inertia(P.platform_mass, np.zeros(3), 1e-3 * np.eye(3)), pin.SE3.Identity())
        for i in range(3):
            u, _ = arm_geometry(i)
            self.frames_e.append(model.addFrame(
                pin.Frame(f"E{i + 1}", jp, pin.SE3(np.eye(3), P.r * u), pin.FrameType.OP_FRAME)))
        self.model, self.data = model, model.createData()
        self._zero = np.zeros(model.nv)

    # -- engine terms
    def mass_matrix(self, q) -> np.ndarray:
        M = self.pin.crba(self.model, self.data, np.asarray(q, float))
        return np.triu(M) + np.triu(M, 1).T

    def bias(self, q, v) -> np.ndarray:
        """Coriolis + gravity, N m and N: M q'' + bias = tau + C^T lambda."""
        return self.pin.nonLinearEffects(self.model, self.data, np.asarray(q, float), np.asarray(v, float)).copy()

    def constraint(self, q, v) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """c (3,) m^2, its Jacobian C (3, 6), the drift dC/dt q' (3,) and c' = C q' (3,), from Pinocchio's
        frame placements, Jacobians, velocities and classical accelerations (at q'' = 0)."""
        pin, model, data = self.pin, self.model, self.data
        q, v = np.asarray(q, float), np.asarray(v, float)
        pin.forwardKinematics(model, data, q, v, self._zero)
        pin.computeJointJacobians(model, data)
        pin.updateFramePlacements(model, data)
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        c, C, drift, cdot = np.empty(3), np.empty((3, model.nv)), np.empty(3), np.empty(3)
        for i, (fb, fe) in enumerate(zip(self.frames_b, self.frames_e)):
            dx = data.oMf[fe].translation - data.oMf[fb].translation
            J = pin.getFrameJacobian(model, data, fe, lwa)[:3] - pin.getFrameJacobian(model, data, fb, lwa)[:3]
            dv = pin.getFrameVelocity(model, data, fe, lwa).linear - pin.getFrameVelocity(model, data, fb, lwa).linear
            da = (pin.getFrameClassicalAcceleration(model, data, fe, lwa).linear
                  - pin.getFrameClassicalAcceleration(model, data, fb, lwa).linear)
            c[i] = dx @ dx - self.params.L2**2
            C[i] = 2.0 * dx @ J
            drift[i] = 2.0 * (dv @ dv + dx @ da)
            cdot[i] = 2.0 * dx @ dv
        return c, C, drift, cdot

    def acceleration(self, q, v, tau_arms) -> np.ndarray:
        """q'' from Pinocchio's constrained forward dynamics: M q'' + bias = tau + C^T lambda with
        C q'' = -(dC/dt q' + 2 a c' + a^2 c), a the Baumgarte rate."""
        c, C, drift, cdot = self.constraint(q, v)
        w = self.baumgarte
        tau = np.zeros(self.model.nv)
        tau[:3] = tau_arms
        gamma = drift + 2.0 * w * cdot + w * w * c
        return self.pin.forwardDynamics(self.model, self.data, np.asarray(q, float), np.asarray(v, float), tau, C,
                                        gamma).copy()

    def consistent_platform(self, theta, p_guess) -> np.ndarray:
        """p with c(theta, p) = 0, by Newton on the engine's own constraint from p_guess."""
        p = np.asarray(p_guess, float).copy()
        for _ in range(20):
            c, C, _, _ = self.constraint(np.r_[theta, p], np.zeros(6))
            if np.max(np.abs(c)) < 1e-15:
                break
            p -= np.linalg.solve(C[:, 3:], c)
        return p

    def simulate(self, run: Run, sign: float = 1.0, rtol: float = PIN_RTOL) -> tuple[np.ndarray, dict]:
        """theta (N, 3) rad on the run's grid, and integrator statistics."""
        from scipy.integrate import solve_ivp

        torque = run.net_torque(sign)

        def rhs(t, x):
            q, v = x[:6], x[6:]
            return np.concatenate([v, self.acceleration(q, v, torque(t, q[:3], v[:3]))])

        p0 = self.consistent_platform(run.theta0, DeltaRobot(self.params).forward_kinematics(run.theta0))
        x0 = np.concatenate([run.theta0, p0, run.dtheta0, np.zeros(3)])
        if np.any(run.dtheta0):  # platform velocity from C q' = 0
            _, C, _, _ = self.constraint(x0[:6], np.zeros(6))
            x0[9:12] = -np.linalg.solve(C[:, 3:], C[:, :3] @ run.dtheta0)
        t0 = time.perf_counter()
        sol = solve_ivp(rhs, (0.0, run.duration), x0, method="DOP853", rtol=rtol, atol=rtol * 1e-2, t_eval=run.t)
        if sol.status != 0:
            raise RuntimeError(f"pinocchio: DOP853 failed on the {run.label} run: {sol.message}")
        c_end = self.constraint(sol.y[:6, -1], sol.y[6:, -1])[0]
        return sol.y[:3].T, {"nfev": sol.nfev, "wall": time.perf_counter() - t0, "drift": float(np.abs(c_end).max()),
                             "integrator": f"DOP853 rtol {rtol:g}"}

