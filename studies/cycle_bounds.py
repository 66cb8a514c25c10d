"""Torque-limited lower bounds on the pick cycle's time: time-optimal (TOPP-RA) and for the cycle's own profile.

Two numbers for a `PickCycle` and a per-joint torque limit |tau_j| <= tau_max:

- `toppra_bound`: the shortest cycle time of any motion along the cycle's path. The corners are not blended,
  so each of the six straight moves is time-optimally parametrized on its own, rest to rest, by TOPP-RA; the
  bound is the sum of the six minimal times and the two dwells.
- `profile_bound`: the shortest cycle time at which the cycle's own jerk-limited reference (`profile`, all
  moves time-scaled together with the dwell held) needs no more than tau_max on any joint.

The first is a lower bound of the second: the profile is one feasible parametrization of the same path.
Both use the rigid-body model of `DeltaRobot.reduced_phys` plus joint friction, taken as the torque the drive
must supply,

    tau = Mbar q'' + cbar + gbar + viscous q' + coulomb sign(q'),

(the plant smooths the sign as tanh(q' / coulomb_eps); the bound takes the sharp limit).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

from model.motion import PickCycle, profile_np
from model.params import DeltaParams
from model.robot import DeltaRobot
from tuning.storage import held_at_warning  # toppra logs at INFO and DEBUG

RATE = 1000.0  # Hz: profile_bound samples every move at least this finely in time
PROFILE_INTERVALS = 2048  # per move, a multiple of 8, so the profile's breaks (multiples of 1/8) are samples
PATH_POINTS = 151  # per move: the straight line is sampled at this many s in [0, 1] for the joint spline
VISCOUS_ITERATIONS = 40  # toppra_bound: at most this many solves per move to tighten the viscous relaxation
VISCOUS_RTOL = 1e-5  # ... until the move's time changes by less than this, relative
SPEED_FLOOR = 1e-3  # ... its tangent and secant are taken at no less than this fraction of the peak path speed
GROWTH_STEPS = 60  # profile_bound doubles its upper cycle time at most this often

InverseDynamics = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


# ---------------------------------------------------------------------- the model, vectorized
@functools.lru_cache(maxsize=4)
def _robot(params: DeltaParams | None) -> DeltaRobot:
    """One `DeltaRobot` per parameter set (building the graph takes a fraction of a second)."""
    return DeltaRobot(params)


def _blocks(m: object, n: int) -> np.ndarray:
    """(n, 3, 3) from CasADi's horizontally stacked (3, 3 n) matrix."""
    return np.asarray(m, float).reshape(3, n, 3).transpose(1, 0, 2)


def _forward(robot: DeltaRobot, q: np.ndarray) -> np.ndarray:
    """p (n, 3) for q (n, 3): the closed-form forward kinematics and two Newton steps on the constraint."""
    n = len(q)
    p = np.asarray(robot.fk(q.T), float).T
    for _ in range(2):
        f = np.asarray(robot.constraint(q.T, p.T), float).T
        p = p - np.linalg.solve(_blocks(robot.phi_p(q.T, p.T), n), f[:, :, None])[:, :, 0]
    return p


def _inverse(robot: DeltaRobot, p: np.ndarray) -> np.ndarray:
    """q (n, 3) for p (n, 3) on the working branch; an unreachable point raises `UnreachableError`."""
    th, disc = robot.ik(p.T)
    th, disc = np.asarray(th, float).T, np.asarray(disc, float).T
    bad = np.flatnonzero(~((disc >= 0).all(axis=1) & (np.abs(th) < 0.5 * math.pi).all(axis=1) & (p[:, 2] < 0)))
    if bad.size:
        robot.inverse_kinematics(p[bad[0]])  # raises, naming the point and the arm
    return th


def _terms(robot: DeltaRobot, phys: np.ndarray, q: np.ndarray, qd: np.ndarray,
           p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mbar (n, 3, 3), cbar (n, 3), gbar (n, 3), J (n, 3, 3) at q, qd (n, 3); p (n, 3) if known."""
    n = len(q)
    p = _forward(robot, q) if p is None else p
    M, c, g, J = robot.reduced_phys(q.T, qd.T, p.T, phys)
    return _blocks(M, n), np.asarray(c, float).T, np.asarray(g, float).T, _blocks(J, n)


def inverse_dynamics(robot: DeltaRobot, m_load: float = 0.0, viscous: float = 0.0,
                     coulomb: float = 0.0) -> InverseDynamics:
    """The joint torque the drives must supply for a motion, by the reduced dynamics plus joint friction.

    tau = Mbar(q) q'' + cbar(q, q') + gbar(q) + viscous q' + coulomb sign(q'), with p = forward_kinematics(q).

    Parameters
    ----------
    robot : DeltaRobot
        The model.
    m_load : float, optional
        Payload, kg.
    viscous : float, optional
        Joint viscous friction, N m s/rad.
    coulomb : float, optional
        Joint Coulomb friction, N m (sharp sign, no smoothing).

    Returns
    -------
    callable
        (q, qd, qdd) -> tau: rad, rad/s, rad/s^2 -> N m; each (3,) or stacked (n, 3), tau of the same shape.
    """
    phys = robot.phys_vector(m_load=m_load)

    def tau(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        q, qd, qdd = (np.asarray(x, float) for x in (q, qd, qdd))
        single = q.ndim == 1
        q, qd, qdd = (x.reshape(-1, 3) for x in (q, qd, qdd))
        M, c, g, _ = _terms(robot, phys, q, qd)
        out = np.einsum("nij,nj->ni", M, qdd) + c + g + viscous * qd + coulomb * np.sign(qd)
        return out[0] if single else out

    return tau


# ---------------------------------------------------------------------- TOPP-RA
def _path_torque(inv_dyn: InverseDynamics, tau_max: float, coulomb: float, viscous: float = 0.0,
                 x_cap: np.ndarray | None = None, sd_tan: np.ndarray | None = None) -> object:
    """The joint torque limit as a `toppra.constraint.JointTorqueConstraint` (interpolation discretization),
    evaluated at all grid points at once; with viscous friction, relaxed into TOPP-RA's form.

    Rigid body and Coulomb friction are a s'' + b s'^2 + c (TOPP-RA's own form); the viscous term
    k sqrt(x), k = viscous q_s, x = s'^2, is not. It is replaced by linear bounds in x: below by the secant
    k x / sqrt(x_cap) (k >= 0; valid for x <= x_cap), above by the tangent k (sd_tan / 2 + x / (2 sd_tan))
    (k >= 0; valid for all x), the other way round for k < 0. The upper limit tau <= tau_max takes the lower
    bound, the lower limit tau >= -tau_max the upper one, and x <= x_cap is a row of its own: every (s'', x)
    the true constraint admits with x <= x_cap stays admitted, and both bounds are exact at x = x_cap = sd_tan^2.
    x_cap, sd_tan: (N+1,), x_cap > 0 and may be inf (secant 0), sd_tan > 0.
    """
    import toppra as ta
    from toppra.constraint.linear_constraint import canlinear_colloc_to_interpolate

    class PathTorque(ta.constraint.JointTorqueConstraint):
        def compute_constraint_params(self, path: ta.interpolator.AbstractGeometricPath,
                                      gridpoints: np.ndarray) -> tuple:
            q, qs, qss = path.eval(gridpoints), path.evald(gridpoints), path.evaldd(gridpoints)
            zero = np.zeros_like(q)
            c = self.inv_dyn(q, zero, zero)
            a = self.inv_dyn(q, zero, qs) - c
            b = self.inv_dyn(q, qs, qss) - c
            c = c + self.fs_coef * np.sign(qs)
            # rows A u + B x + C <= 0 (F = I, g = 0): tau_up <= tau_max, -tau_lo <= tau_max (, x <= x_cap)
            if viscous == 0.0:
                A, B, C = np.hstack([a, -a]), np.hstack([b, -b]), np.hstack([c - tau_max, -c - tau_max])
            else:
                k = viscous * qs
                secant = k / np.sqrt(x_cap)[:, None]  # slope in x, no offset
                t_slope, t_off = k / (2.0 * sd_tan[:, None]), k * sd_tan[:, None] / 2.0
                up = k >= 0  # the lower bound of k sqrt(x): the secant for k >= 0, the tangent for k < 0
                b_up, c_up = b + np.where(up, secant, t_slope), c + np.where(up, 0.0, t_off)
                b_lo, c_lo = b + np.where(up, t_slope, secant), c + np.where(up, t_off, 0.0)
                finite = np.isfinite(x_cap)
                A = np.column_stack([a, -a, np.zeros(len(a))])
                B = np.column_stack([b_up, -b_lo, finite.astype(float)])
                C = np.column_stack([c_up - tau_max, -c_lo - tau_max, np.where(finite, -x_cap, -1.0)])
            m = A.shape[1]
            return canlinear_colloc_to_interpolate(A, B, C, np.eye(m), np.zeros(m), None, None, gridpoints,
                                                   identical=True)

    return PathTorque(inv_dyn, np.tile([-tau_max, tau_max], (3, 1)), np.full(3, coulomb),
                      discretization_scheme=ta.constraint.DiscretizationType.Interpolation)


class _VertexLP:
    """TOPP-RA's stage-wise linear program in (u, x) = (s'', s'^2), solved by enumerating the vertices.

    Stands in for toppra's seidel solver on the viscous relaxation: as the relaxation tightens, its rows come
    to nearly coincide with the bounds the algorithm puts on x (the solution rides on the previous one, the
    cap), and the seidel solver (absolute tolerances, warm-started) was seen to report such stages infeasible
    where scipy's linprog solves them. Here every pair of rows is intersected and the best point feasible to
    a relative tolerance is taken: a few dozen rows, so a few hundred points.

    Parameters
    ----------
    constraint : toppra constraint
        The constraint (`_path_torque`); its rows are evaluated once, on `grid`.
    path : toppra path
        The joint path.
    grid : numpy.ndarray
        (N+1,) the path discretization.
    """

    BOX = 1e8  # |u|, |x| <= BOX, as toppra's seidel solver (keeps the programs bounded)
    RTOL = 1e-9

    def __init__(self, constraint: object, path: object, grid: np.ndarray) -> None:
        a, b, c, F, g, _, _ = constraint.compute_constraint_params(path, grid)
        self._rows = (a @ F.T, b @ F.T, c @ F.T - g)  # (N+1, m) each: A u + B x + C <= 0
        self._deltas = np.diff(grid)

    def get_no_vars(self) -> int:
        return 2

    def get_no_stages(self) -> int:
        return len(self._deltas)

    def get_deltas(self) -> np.ndarray:
        return self._deltas

    def setup_solver(self) -> None:
        pass

    def close_solver(self) -> None:
        pass

    def solve_stagewise_optim(self, i: int, H: object, g: np.ndarray, x_min: float, x_max: float,
                              x_next_min: float, x_next_max: float) -> np.ndarray:
        """argmin g . (u, x) at stage i subject to its rows, x_min <= x <= x_max and
        x_next_min <= x + 2 delta_i u <= x_next_max (a NaN bound: none); (NaN, NaN) if infeasible."""
        A, B, C = (r[i] for r in self._rows)
        extra = [(1.0, 0.0, -self.BOX), (-1.0, 0.0, -self.BOX), (0.0, 1.0, -self.BOX), (0.0, -1.0, -self.BOX)]
        if not math.isnan(x_min):
            extra.append((0.0, -1.0, x_min))
        if not math.isnan(x_max):
            extra.append((0.0, 1.0, -x_max))
        if i < len(self._deltas):
            d2 = 2.0 * self._deltas[i]
            if not math.isnan(x_next_min):
                extra.append((-d2, -1.0, x_next_min))
            if not math.isnan(x_next_max):
                extra.append((d2, 1.0, -x_next_max))
        e = np.array(extra)
        A, B, C = np.concatenate([A, e[:, 0]]), np.concatenate([B, e[:, 1]]), np.concatenate([C, e[:, 2]])
        n = np.hypot(A, B)
        keep = n > 0
        if np.any(C[~keep] > 0):  # a row 0 <= -C that fails
            return np.array([np.nan, np.nan])
        A, B, C = A[keep] / n[keep], B[keep] / n[keep], C[keep] / n[keep]
        j, k = np.triu_indices(len(A), 1)
        det = A[j] * B[k] - A[k] * B[j]
        ok = np.abs(det) > 1e-14
        j, k, det = j[ok], k[ok], det[ok]
        u = (B[j] * C[k] - B[k] * C[j]) / det
        x = (A[k] * C[j] - A[j] * C[k]) / det
        slack = A[:, None] * u + B[:, None] * x + C[:, None]
        feasible = np.all(slack <= self.RTOL * (1.0 + np.abs(u) + np.abs(x)), axis=0)
        if not feasible.any():
            return np.array([np.nan, np.nan])
        obj = np.where(feasible, g[0] * u + g[1] * x, np.inf)
        best = int(np.argmin(obj))
        return np.array([u[best], x[best]])


def _move_time(robot: DeltaRobot, start: np.ndarray, delta: np.ndarray, tau_max: float, m_load: float,
               viscous: float, coulomb: float, gridpoints: int) -> float:
    """The TOPP-RA minimal time (s) of one straight move, rest to rest; RuntimeError if infeasible.

    With viscous friction, the relaxation of `_path_torque` is tightened over a few solves: the secant's cap
    is the previous solution's x (an upper bound of the optimum's: each relaxation admits more than the true
    limit), the tangent is at its speed. Each solve gives a lower bound; at the fixed point both are exact.
    """
    import toppra as ta

    ss = np.linspace(0.0, 1.0, PATH_POINTS)
    path = ta.SplineInterpolator(ss, _inverse(robot, start + np.outer(ss, delta)))
    rigid = inverse_dynamics(robot, m_load)  # friction is added in the constraint
    grid = np.linspace(0.0, 1.0, gridpoints + 1)

    def solve(cons: object, stage_lp: bool) -> np.ndarray | None:
        """The path speed at the grid points (N+1,), None if TOPP-RA finds no parametrization."""
        algo = ta.algorithm.TOPPRA([cons], path, gridpoints=grid, solver_wrapper="seidel")
        if stage_lp:
            algo.solver_wrapper = _VertexLP(cons, path, grid)
        _, sd, _ = algo.compute_parameterization(0.0, 0.0)
        return sd if sd is not None and np.all(np.isfinite(sd)) else None

    def duration(sd: np.ndarray) -> float:
        return float(np.sum(2.0 * np.diff(grid) / (sd[1:] + sd[:-1])))

    where = f"the move from {np.round(start, 4).tolist()} m by {np.round(delta, 4).tolist()} m"
    fail = f"toppra_bound: {where} has no motion within |tau| <= {tau_max:g} N m (TOPP-RA found no parametrization)"
    # without the viscous term first: infeasible then, infeasible with it (it vanishes at vanishing speed)
    sd = solve(_path_torque(rigid, tau_max, coulomb), stage_lp=False)
    if sd is None:
        raise RuntimeError(fail)
    T = duration(sd)
    if viscous == 0.0:
        return T
    x_cap = np.full(len(grid), np.inf)
    for _ in range(VISCOUS_ITERATIONS):
        floor = SPEED_FLOOR * float(sd.max())  # keeps the tangent's slope and the secant's finite at rest
        sd = solve(_path_torque(rigid, tau_max, coulomb, viscous, x_cap, np.maximum(sd, floor)), stage_lp=True)
        if sd is None:  # a relaxation of the true constraint admits no motion: neither does the true one
            raise RuntimeError(fail)
        x_cap = np.minimum(x_cap, np.maximum(sd, floor) ** 2)
        T_new = duration(sd)
        if abs(T_new - T) <= VISCOUS_RTOL * T:
            return T_new
        T = T_new
    raise RuntimeError(f"toppra_bound: {where}: the viscous relaxation did not converge in {VISCOUS_ITERATIONS} "
                       "solves")


def toppra_bound(cycle: PickCycle, params: DeltaParams | None = None, tau_max: float = 30.0, m_load: float = 0.0,
                 viscous: float = 0.0, coulomb: float = 0.0, gridpoints: int = 200) -> float:
    """The shortest cycle time of any motion along the cycle's path under |tau_j| <= tau_max (TOPP-RA).

    Each of the six straight moves (the corners are not blended: the platform stops at each) is parametrized
    on its own, rest to rest: the line is sampled at `PATH_POINTS` values of s in [0, 1], each point is mapped
    by the inverse kinematics, and a cubic spline `toppra.SplineInterpolator` through them is the joint path
    q(s). TOPP-RA (`toppra.algorithm.TOPPRA`, a `JointTorqueConstraint` with the interpolation
    discretization) gives the minimal time of each; the bound is their sum plus the two dwells.

    Coulomb friction is TOPP-RA's dry friction, coulomb sign(q_s). Viscous friction, viscous q_s s', is not of
    TOPP-RA's form a s'' + b s'^2 + c; it is relaxed into linear bounds in s'^2 that admit every motion the
    true limit admits (`_path_torque`), tightened over a few solves until they are exact at the solution.

    Parameters
    ----------
    cycle : PickCycle
        The cycle; its cycle_time does not matter, only its path and dwell.
    params : DeltaParams or None, optional
        The robot; None: the paper's.
    tau_max : float, optional
        Per-joint torque limit, N m.
    m_load : float, optional
        Payload, kg.
    viscous : float, optional
        Joint viscous friction, N m s/rad.
    coulomb : float, optional
        Joint Coulomb friction, N m.
    gridpoints : int, optional
        TOPP-RA stages per move. The discretization errs on the long side, by first order in the stage: at
        200, by about 0.1 % without viscous friction and up to about 1 % with strong viscous friction.

    Returns
    -------
    float
        s, the lower bound on the cycle time.

    Raises
    ------
    RuntimeError
        If a move cannot be traversed within the limit (TOPP-RA finds no parametrization, e.g. gravity
        alone needs more than tau_max).
    """
    robot = _robot(params)
    total = 2.0 * cycle.dwell
    with held_at_warning("toppra"):
        for m in cycle.moves():
            delta = np.asarray(m.delta, float)
            if np.linalg.norm(delta) > 0.0:
                total += _move_time(robot, np.asarray(m.start, float), delta, tau_max, m_load, viscous, coulomb,
                                    gridpoints)
    return total


# ---------------------------------------------------------------------- the cycle's own profile
def _profile_coefficients(robot: DeltaRobot, cycle: PickCycle, m_load: float, viscous: float, coulomb: float,
                          intervals: int) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """Per move with a nonzero stroke: (its duration in `cycle`, A, B, C), each (intervals + 1, 3), such that
    the torque along it on the profile with move duration D is tau(u) = A(u) / D^2 + B(u) / D + C(u).

    On the path p(u) = start + delta s(u): q' = q_u / D, q'' = q_uu / D^2, with q_u = J^-1 delta s_u and
    q_uu = J^-1 (delta s_uu - Jdot q_u); Jdot q_u is cbar(q, q_u) of a unit platform mass and no arms
    (cbar = m_p J^T Jdot q').
    """
    phys = robot.phys_vector(m_load=m_load)
    unit = np.array([0.0, 1.0, 0.0])
    u = np.linspace(0.0, 1.0, intervals + 1)
    s, s_u, s_uu = (profile_np(u, k) for k in range(3))
    out = []
    for m in cycle.moves():
        delta = np.asarray(m.delta, float)
        if not np.linalg.norm(delta) > 0.0:
            continue
        p = np.asarray(m.start, float) + np.outer(s, delta)
        q = _inverse(robot, p)
        _, _, _, J = _terms(robot, phys, q, np.zeros_like(q), p)
        q_u = np.linalg.solve(J, np.outer(s_u, delta)[:, :, None])[:, :, 0]
        _, jdot_qu, _, _ = _terms(robot, unit, q, q_u, p)
        jdot_qu = np.linalg.solve(J.transpose(0, 2, 1), jdot_qu[:, :, None])[:, :, 0]
        q_uu = np.linalg.solve(J, (np.outer(s_uu, delta) - jdot_qu)[:, :, None])[:, :, 0]
        M, c, g, _ = _terms(robot, phys, q, q_u, p)
        A = np.einsum("nij,nj->ni", M, q_uu) + c
        out.append((m.duration, A, viscous * q_u, g + coulomb * np.sign(q_u)))
    return out


def profile_bound(cycle: PickCycle, params: DeltaParams | None = None, tau_max: float = 30.0, m_load: float = 0.0,
                  viscous: float = 0.0, coulomb: float = 0.0, tol: float = 1e-4) -> float:
    """The shortest cycle time at which the cycle's own profile needs no more than tau_max on any joint.

    The cycle is time-scaled by its cycle_time with the dwell held: every move keeps its jerk-limited profile
    and its duration scales as cycle_time - 2 dwell. The torque is the inverse dynamics along the moves
    (`inverse_dynamics`), sampled at `PROFILE_INTERVALS` + 1 points per move (the profile's breaks among
    them) and at least at `RATE`; in the dwells the platform is at rest at the move ends, which are samples,
    and needs gravity only. The edge is found by bisection on cycle_time between 2 dwell (infeasible: moves
    of no time) and an upper value that is feasible (the given cycle_time, doubled above 2 dwell until
    feasible), to `tol`; the peak torque is taken to grow as the cycle gets faster.

    Parameters
    ----------
    cycle : PickCycle
        The cycle: its path, profile and dwell; its cycle_time is the first upper value tried.
    params : DeltaParams or None, optional
        The robot; None: the paper's.
    tau_max : float, optional
        Per-joint torque limit, N m.
    m_load : float, optional
        Payload, kg.
    viscous : float, optional
        Joint viscous friction, N m s/rad.
    coulomb : float, optional
        Joint Coulomb friction, N m.
    tol : float, optional
        s, the width of the final bracket.

    Returns
    -------
    float
        s, the feasible end of the final bracket: a cycle time at which the profile is within the limit.

    Raises
    ------
    RuntimeError
        If the torque at vanishing speed (gravity, and Coulomb friction along the moves) already exceeds
        tau_max somewhere on the path, at rest included: no cycle time is feasible.
    """
    robot = _robot(params)
    lo = 2.0 * cycle.dwell
    intervals = PROFILE_INTERVALS
    while True:
        moves = _profile_coefficients(robot, cycle, m_load, viscous, coulomb, intervals)
        slow = max(float(np.abs(C).max()) for _, _, _, C in moves)
        if slow > tau_max:
            raise RuntimeError(f"profile_bound: the path needs {slow:.4g} N m at rest or vanishing speed "
                               f"(gravity, Coulomb friction), above tau_max = {tau_max:g} N m")

        def peak(T: float) -> float:
            """N m: the peak |tau| over the moves and joints at cycle time T."""
            scale = (T - 2.0 * cycle.dwell) / (cycle.cycle_time - 2.0 * cycle.dwell)
            out = 0.0
            for D0, A, B, C in moves:
                D = D0 * scale
                out = max(out, float(np.abs(A / D**2 + B / D + C).max()))
            return out

        hi = cycle.cycle_time
        for _ in range(GROWTH_STEPS):
            if peak(hi) <= tau_max:
                break
            hi = lo + 2.0 * (hi - lo)
        else:
            raise RuntimeError(f"profile_bound: no feasible cycle time found up to {hi:.4g} s")
        a = lo
        while hi - a > tol:
            mid = 0.5 * (a + hi)
            if peak(mid) <= tau_max:
                hi = mid
            else:
                a = mid
        longest = max(D0 for D0, *_ in moves) * (hi - lo) / (cycle.cycle_time - lo)
        if longest * RATE <= intervals:
            return hi
        intervals = 8 * math.ceil(longest * RATE / 8) + 8
