"""studies.cycle_bounds: the time-optimal (TOPP-RA) and the profile's torque-limited cycle times of the pick cycle.

The checks are independent of the module's own route: the profile's torque is recomputed from `PickCycle.sample`
with finite differences in time, and TOPP-RA's move times are recomputed by the classic phase-plane integration
(Bobrow: forward at the largest, backward at the smallest admissible s'', the lower envelope of the two) on a fine
grid, with the joint path by finite differences of the inverse kinematics and the viscous term exact in s'."""

import logging

import numpy as np
import pytest

from model.motion import PickCycle
from studies.cycle_bounds import inverse_dynamics, profile_bound, toppra_bound

TAU_MAX = 30.0  # N m


@pytest.fixture(scope="module")
def cycle():
    return PickCycle()  # 25/305/25 mm at z = -0.7 m, dwell 0.1 s


@pytest.fixture(scope="module")
def bounds(cycle):
    return {m: (toppra_bound(cycle, tau_max=TAU_MAX, m_load=m), profile_bound(cycle, tau_max=TAU_MAX, m_load=m))
            for m in (0.0, 1.0)}


def profile_peak(robot, cycle, m_load=0.0, rate=20000.0, h=1e-5):
    """N m: the peak |tau| over the joints along one cycle's moves, from `PickCycle.sample`: q by the inverse
    kinematics, q' = J^-1 p', q'' by central differences of q' in time."""
    lead = cycle.lead_in.duration
    ts = lead + np.arange(0.0, cycle.cycle_time, 1.0 / rate)

    def q_qd(t):
        p, dp = cycle.sample(t, 0), cycle.sample(t, 1)
        q = np.asarray(robot.ik(p.T)[0]).T
        J = np.asarray(robot.reduced_phys(q.T, np.zeros_like(q).T, p.T, robot.phys_vector())[3])
        J = J.reshape(3, len(t), 3).transpose(1, 0, 2)
        return q, np.linalg.solve(J, dp[:, :, None])[:, :, 0]

    q, qd = q_qd(ts)
    qdd = (q_qd(ts + h)[1] - q_qd(ts - h)[1]) / (2 * h)
    return float(np.abs(inverse_dynamics(robot, m_load)(q, qd, qdd)).max())


def bobrow_time(robot, start, delta, tau_max, m_load=0.0, viscous=0.0, coulomb=0.0, n=4000):
    """s: the torque-limited time-optimal rest-to-rest time of the straight move start -> start + delta, by
    forward-backward integration of x = s'^2 (dx/ds = 2 s'') in the phase plane on n steps of s."""
    s = np.linspace(0.0, 1.0, n + 1)
    ds = s[1]
    P = start + np.outer(s, delta)
    q = np.array([robot.inverse_kinematics(p) for p in P])
    q_s = np.gradient(q, ds, axis=0, edge_order=2)
    q_ss = np.gradient(q_s, ds, axis=0, edge_order=2)
    M, c, g, _ = robot.reduced_phys(q.T, q_s.T, P.T, robot.phys_vector(m_load=m_load))
    M = np.asarray(M).reshape(3, n + 1, 3).transpose(1, 0, 2)
    # tau = a s'' + b s'^2 + v s' + c0 (cbar is quadratic in q' = q_s s')
    a = np.einsum("nij,nj->ni", M, q_s)
    b = np.einsum("nij,nj->ni", M, q_ss) + np.asarray(c).T
    v = viscous * q_s
    c0 = np.asarray(g).T + coulomb * np.sign(q_s)

    def accel_range(i, x):
        rest = b[i] * x + v[i] * np.sqrt(x) + c0[i]
        lo, hi = (-tau_max - rest) / a[i], (tau_max - rest) / a[i]
        return np.where(a[i] > 0, lo, hi).max(), np.where(a[i] > 0, hi, lo).min()

    fw, bw = np.zeros(n + 1), np.zeros(n + 1)
    for i in range(n):
        fw[i + 1] = fw[i] + 2 * ds * accel_range(i, fw[i])[1]
        bw[n - i - 1] = bw[n - i] - 2 * ds * accel_range(n - i, bw[n - i])[0]
    x = np.minimum(fw, bw)
    assert (x >= 0).all()
    # the envelope never left the admissible region (no velocity-limit curve on the way)
    assert all(np.subtract(*accel_range(i, x[i])) <= 1e-9 for i in range(n + 1))
    sd = np.sqrt(x)
    return float(np.sum(2 * ds / (sd[1:] + sd[:-1])))


def test_the_time_optimal_bound_is_below_the_profile_bound(bounds, cycle):
    for lower, profile in bounds.values():
        assert 2 * cycle.dwell < lower < profile
    assert bounds[0.0][0] == pytest.approx(0.5376, abs=2e-3)  # the measured values, as a regression guard
    assert bounds[0.0][1] == pytest.approx(0.6557, abs=2e-3)


def test_profile_bound_is_the_edge_of_the_torque_limit(robot, bounds, cycle):
    T = bounds[0.0][1]
    assert profile_peak(robot, cycle.replace(cycle_time=1.001 * T)) <= TAU_MAX
    assert profile_peak(robot, cycle.replace(cycle_time=0.98 * T)) > TAU_MAX
    # sharper: at the bound itself (the feasible end of a 1e-4 s bracket, ~0.012 N m) the peak is the limit
    assert TAU_MAX - 0.03 <= profile_peak(robot, cycle.replace(cycle_time=T)) <= TAU_MAX + 0.003


@pytest.mark.parametrize("kw", [{}, {"viscous": 2.0, "coulomb": 1.0, "m_load": 1.0}])
def test_toppra_matches_an_independent_phase_plane_integration(robot, kw):
    # no up and down strokes: the cycle is the across and back moves and the two dwells
    flat = PickCycle(up=0.0, down=0.0)
    moves = [m for m in flat.moves() if np.linalg.norm(m.delta) > 0]
    assert [m.name for m in moves] == ["across", "back"]
    expected = sum(bobrow_time(robot, np.array(m.start), np.array(m.delta), TAU_MAX, **kw) for m in moves)
    got = toppra_bound(flat, tau_max=TAU_MAX, **kw) - 2 * flat.dwell
    assert got == pytest.approx(expected, rel=0.01)


def test_payload_lengthens_both_bounds(bounds):
    assert bounds[1.0][0] > 1.05 * bounds[0.0][0]
    assert bounds[1.0][1] > 1.05 * bounds[0.0][1]


def test_friction_lengthens_the_profile_bound(cycle, bounds):
    assert profile_bound(cycle, tau_max=TAU_MAX, viscous=0.5, coulomb=1.0) > bounds[0.0][1]


def test_gravity_above_the_limit_is_an_error_and_toppra_logging_is_put_back(cycle):
    log = logging.getLogger("toppra")
    before = log.level
    with pytest.raises(RuntimeError, match="toppra_bound"):
        toppra_bound(cycle, tau_max=2.0)
    assert log.level == before
    with pytest.raises(RuntimeError, match="at rest"):
        profile_bound(cycle, tau_max=2.0)
