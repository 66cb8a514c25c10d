"""The Delta robot in MuJoCo, with soft forearm constraints (the cross-check's second engine,
studies/crosscheck.py and docs/crosscheck.md). MuJoCo is imported when a model is built."""

from __future__ import annotations

import time

import numpy as np

from model import DeltaParams, DeltaRobot
from studies.baselines.multibody import Run, arm_body, arm_geometry, grid_points, require, steps_per_sample

MJ_DAMPING_RATIO = 0.5  # solref[1]; solref[0] = 2 dt, the smallest time constant MuJoCo accepts by default
MJ_IMPEDANCE = 0.9999  # solimp d0 = dwidth, MuJoCo's largest (the hardest constraint)


class MujocoDelta:
    """The Delta robot in MuJoCo, with soft forearm constraints.

    Arms: hinge bodies at A_i about v_i (mass m1 + m_b, centre of mass and inertia as in PinocchioDelta), site
    B_i at the elbow. Platform: one body on three slide joints, mass mp + 3 m_b + m_load, sites E_i. Forearms:
    massless spatial tendons B_i-E_i, each held at length L2 by a tendon equality constraint with
    solref = (2 dt, damping ratio) and solimp d = 0.9999. Motors on the hinges apply the net torque, which
    mjcb_control sets at every RK4 stage from the stage's time and state.
    """

    name = "mujoco"
    kind = "soft"

    def __init__(self, params: DeltaParams | None = None, dt: float = 1e-5,
                 damping_ratio: float = MJ_DAMPING_RATIO, impedance: float = MJ_IMPEDANCE) -> None:
        self.mujoco = require("mujoco")
        self.params = params or DeltaParams()
        self.steps = steps_per_sample(dt)
        self.dt, self.damping_ratio, self.impedance = float(dt), float(damping_ratio), float(impedance)
        self.model = self.mujoco.MjModel.from_xml_string(self.xml())
        self.data = self.mujoco.MjData(self.model)

    def xml(self) -> str:
        P = self.params
        mass, com, i_com = arm_body(P)

        def vec(v) -> str:
            return " ".join(f"{float(x):.17g}" for x in v)

        # MuJoCo's tendon equality holds length - length0 = polycoef[0], length0 at qpos = 0: the arms level
        # (theta = 0) and the platform at the base centre, where |E_i - B_i| = R + L1 - r.
        offset = P.L2 - (P.R + P.L1 - P.r)
        solref = f"{2.0 * self.dt:.17g} {self.damping_ratio:.17g}"
        solimp = f"{self.impedance:.17g} {self.impedance:.17g} 0.001 0.5 2"
        arms, sites, tendons, equalities, motors = [], [], [], [], []
        for i in range(3):
            u, v = arm_geometry(i)
            n = i + 1
            arms.append(
                f'<body name="arm{n}" pos="{vec(P.R * u)}">'
                f'<joint name="theta{n}" type="hinge" axis="{vec(v)}"/>'
                f'<inertial pos="{vec(com * u)}" mass="{mass:.17g}" diaginertia="{vec([i_com] * 3)}"/>'
                f'<site name="B{n}" pos="{vec(P.L1 * u)}"/></body>')
            sites.append(f'<site name="E{n}" pos="{vec(P.r * u)}"/>')
            tendons.append(f'<spatial name="forearm{n}"><site site="B{n}"/><site site="E{n}"/></spatial>')
            equalities.append(f'<tendon tendon1="forearm{n}" polycoef="{offset:.17g} 0 0 0 0" solref="{solref}" '
                              f'solimp="{solimp}"/>')
            motors.append(f'<motor joint="theta{n}" gear="1"/>')
        nl = "\n  "
        return f"""<mujoco model="delta">
<option timestep="{self.dt:.17g}" integrator="RK4" gravity="0 0 {-P.g:.17g}" solver="Newton" iterations="50"
        tolerance="1e-15" ls_tolerance="1e-12">
  <flag contact="disable"/>
</option>
<worldbody>
  {nl.join(arms)}
  <body name="platform">
    <joint name="px" type="slide" axis="1 0 0"/><joint name="py" type="slide" axis="0 1 0"/>
    <joint name="pz" type="slide" axis="0 0 1"/>
    <inertial pos="0 0 0" mass="{P.platform_mass:.17g}" diaginertia="1e-3 1e-3 1e-3"/>
    {nl.join(sites)}
  </body>
</worldbody>
<tendon>
  {nl.join(tendons)}
</tendon>
<equality>
  {nl.join(equalities)}
</equality>
<actuator>
  {nl.join(motors)}
</actuator>
</mujoco>
"""

    def mass_matrix(self, q) -> np.ndarray:
        mj, m, d = self.mujoco, self.model, self.data
        d.qpos[:] = q
        mj.mj_forward(m, d)
        M, res = np.zeros((m.nv, m.nv)), np.zeros(m.nv)
        for j, e in enumerate(np.eye(m.nv)):  # column by column: mj_mulM is the same in MuJoCo 3 and 4
            mj.mj_mulM(m, d, res, e)
            M[:, j] = res
        return M

    def bias(self, q, v) -> np.ndarray:
        d = self.data
        d.qpos[:], d.qvel[:] = q, v
        self.mujoco.mj_forward(self.model, d)
        return d.qfrc_bias.copy()

    def simulate(self, run: Run, sign: float = 1.0, held: bool = False) -> tuple[np.ndarray, dict]:
        """theta (N, 3) rad on the run's grid. held=True: the torque is evaluated once per step and held over
        it (for contrast; it converges at first order)."""
        mj, m, d = self.mujoco, self.model, self.data
        torque = run.net_torque(sign)
        mj.mj_resetData(m, d)
        d.qpos[:3] = run.theta0
        d.qpos[3:] = DeltaRobot(self.params).forward_kinematics(run.theta0)
        d.qvel[:3] = run.dtheta0
        if np.any(run.dtheta0):  # platform velocity from the tendon Jacobian: J q' = 0
            mj.mj_forward(m, d)
            J = d.ten_J.reshape(3, m.nv)
            d.qvel[3:] = -np.linalg.solve(J[:, 3:], J[:, :3] @ run.dtheta0)

        def stage(model, data) -> None:  # called by mj_forward at every RK4 stage, time and state set
            data.ctrl[:] = torque(data.time, data.qpos[:3], data.qvel[:3])

        n = grid_points(run.duration)
        theta = np.empty((n + 1, 3))
        theta[0] = d.qpos[:3]
        t0 = time.perf_counter()
        previous = mj.get_mjcb_control()
        try:
            if held:
                mj.set_mjcb_control(None)
                for k in range(n):
                    for _ in range(self.steps):
                        stage(m, d)
                        mj.mj_step(m, d)
                    theta[k + 1] = d.qpos[:3]
            else:
                mj.set_mjcb_control(stage)
                mj.mj_forward(m, d)
                for k in range(n):
                    mj.mj_step(m, d, self.steps)
                    theta[k + 1] = d.qpos[:3]
        finally:
            mj.set_mjcb_control(previous)
        if not np.all(np.isfinite(theta)):
            raise RuntimeError(f"mujoco: the {run.label} run diverged at dt = {self.dt:g} s")
        return theta, {"wall": time.perf_counter() - t0, "drift": float(np.abs(d.ten_length - self.params.L2).max())}

