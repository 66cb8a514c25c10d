"""The drive between law and plant: saturation, velocity limit and joint friction as
CasADi expressions of a parameter vector (so scenarios change numbers, not graphs)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from model import DeltaRobot
from model.scenarios import Drive

BIG = 1e300  # "no limit", finite so that the graph stays NaN-free
N_DRIVE = 3 + 3 + 3 + 3 + 1 + 3  # phys, tau_max, viscous, coulomb, coulomb_eps, v_max


def drive_vector(drive: Drive, plant: DeltaRobot) -> np.ndarray:
    """[phys (3), tau_max (3), viscous (3), coulomb (3), coulomb_eps, v_max (3)] for the plant."""
    phys = plant.phys_vector(m_load=plant.params.m_load + drive.m_load, m1=drive.mismatch_m1,
                             m_b=drive.mismatch_m_b, I_ly=drive.mismatch_I_ly)
    tmax = BIG if drive.tau_max is None else drive.tau_max
    vmax = BIG if drive.v_max is None else drive.v_max
    return np.concatenate([phys, np.full(3, tmax), np.full(3, drive.viscous), np.full(3, drive.coulomb),
                           [drive.coulomb_eps], np.full(3, vmax)])


def split(v: ca.SX) -> dict[str, ca.SX]:
    return {"phys": v[0:3], "tau_max": v[3:6], "viscous": v[6:9], "coulomb": v[9:12], "eps": v[12],
            "v_max": v[13:16]}


V_BAND = 0.05  # the torque that pushes |theta'| further fades to zero over the last 5 % below v_max


def applied(tau_cmd: ca.SX, dtheta: ca.SX, dv: dict[str, ca.SX]) -> ca.SX:
    """What the drive delivers: tau_cmd clipped to +-tau_max; torque that pushes |theta'|
    towards v_max fades linearly to zero over the last V_BAND of it (continuous, so that
    the integrator does not chatter)."""
    tau = ca.fmin(ca.fmax(tau_cmd, -dv["tau_max"]), dv["tau_max"])
    fade = ca.fmin(ca.fmax((dv["v_max"] - ca.fabs(dtheta)) / (V_BAND * dv["v_max"]), 0.0), 1.0)
    return ca.if_else(tau * dtheta > 0, fade * tau, tau)


def friction(dtheta: ca.SX, dv: dict[str, ca.SX]) -> ca.SX:
    """Viscous plus smoothed Coulomb joint friction, N m (opposes theta')."""
    return dv["viscous"] * dtheta + dv["coulomb"] * ca.tanh(dtheta / dv["eps"])
