"""The drive between law and plant: saturation, velocity limit and joint friction as
CasADi expressions of named parameter blocks (so scenarios change numbers, not graphs)."""

from __future__ import annotations

import math

import casadi as ca

from model import DeltaRobot
from model.scenarios import Drive

BIG = 1e300  # "no limit", finite so that the graph stays NaN-free


def drive_values(drive: Drive, plant: DeltaRobot) -> dict[str, object]:
    """The numbers of the drive blocks of the parameter layout (controllers/layout.py).

    Parameters
    ----------
    drive : Drive
        The scenario's drive (saturation, friction, velocity limit, payload, mass mismatch).
    plant : DeltaRobot
        The plant, whose parameters the payload and the mismatch factors modify.

    Returns
    -------
    dict of str to object
        phys [arm inertia kg m^2, platform mass kg, arm gravity N m], tau_max N m, viscous N m s/rad,
        coulomb N m, coulomb_eps rad/s, v_max rad/s; a missing limit is `BIG`.
    """
    phys = plant.phys_vector(m_load=plant.params.m_load + drive.m_load, m1=drive.mismatch_m1,
                             m_b=drive.mismatch_m_b, I_ly=drive.mismatch_I_ly)
    return {"phys": phys, "tau_max": BIG if drive.tau_max is None else drive.tau_max,
            "viscous": plant.params.viscous if drive.viscous is None else drive.viscous,
            "coulomb": plant.params.coulomb if drive.coulomb is None else drive.coulomb,
            "coulomb_eps": drive.coulomb_eps,
            "v_max": BIG if drive.v_max is None else drive.v_max}


def sensing_values(drive: Drive, sample_rate: float | None) -> dict[str, float]:
    """The numbers of the sensing blocks, read by the sampled-data loop only.

    Parameters
    ----------
    drive : Drive
        The scenario's drive (delay, encoder, velocity source and filter).
    sample_rate : float or None
        Hz; None for continuous control.

    Returns
    -------
    dict of str to float
        delay (1: one sample), quant_step rad (0: none), difference_velocity (1: on), filter_alpha (the
        first-order filter's coefficient per sample); all zero when `sample_rate` is None.
    """
    if sample_rate is None:
        return {"delay": 0.0, "quant_step": 0.0, "difference_velocity": 0.0, "filter_alpha": 0.0}
    ts = 1.0 / sample_rate
    return {"delay": 1.0 if drive.delay else 0.0,
            "quant_step": 0.0 if drive.encoder_counts is None else 2 * math.pi / drive.encoder_counts,
            "difference_velocity": 1.0 if drive.velocity == "difference" else 0.0,
            "filter_alpha": 1.0 - math.exp(-2 * math.pi * drive.velocity_filter_hz * ts)}


V_BAND = 0.05  # the torque that pushes |theta'| further fades to zero over the last 5 % below v_max


def applied(tau_cmd: ca.SX, dtheta: ca.SX, dv: dict[str, ca.SX]) -> ca.SX:
    """The torque the drive delivers.

    tau_cmd is clipped to +-tau_max; torque that pushes |theta'| towards v_max fades linearly to
    zero over the last `V_BAND` of it (continuous, so that the integrator does not chatter).

    Parameters
    ----------
    tau_cmd : casadi.SX
        Commanded torque (3,), N m.
    dtheta : casadi.SX
        Joint velocity (3,), rad/s.
    dv : dict of str to casadi.SX
        The drive blocks by name (tau_max N m and v_max rad/s are read).

    Returns
    -------
    casadi.SX
        Applied torque (3,), N m.
    """
    tau = ca.fmin(ca.fmax(tau_cmd, -dv["tau_max"]), dv["tau_max"])
    fade = ca.fmin(ca.fmax((dv["v_max"] - ca.fabs(dtheta)) / (V_BAND * dv["v_max"]), 0.0), 1.0)
    return ca.if_else(tau * dtheta > 0, fade * tau, tau)


def friction(dtheta: ca.SX, dv: dict[str, ca.SX]) -> ca.SX:
    """Viscous plus smoothed Coulomb joint friction, viscous theta' + coulomb tanh(theta' / coulomb_eps).

    Parameters
    ----------
    dtheta : casadi.SX
        Joint velocity (3,), rad/s.
    dv : dict of str to casadi.SX
        The drive blocks by name (viscous N m s/rad, coulomb N m, coulomb_eps rad/s are read).

    Returns
    -------
    casadi.SX
        Friction torque (3,), N m, in the direction of theta' (the plant subtracts it).
    """
    return dv["viscous"] * dtheta + dv["coulomb"] * ca.tanh(dtheta / dv["coulomb_eps"])
