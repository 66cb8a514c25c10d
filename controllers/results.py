"""Results of closed-loop runs and their metrics (docs/conventions.md).

Conventions: e1 = theta - theta_ref; costs over the whole horizon from the
start pose; RMS, max error, RMS tau and chattering after 1 s; convergence is
the earliest time after which |e1| stays below 2 mrad; peak |tau| includes t = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pandas as pd

from model.errors import InputError
from model.motion import PickCycle

QUAD_NAMES = ("ise", "iae", "itae", "effort", "excess")
CONVERGENCE_BAND = 2e-3  # rad
SETTLE_AFTER = 1.0  # s, start of the window for RMS, max error, RMS tau and chattering

# metrics() column -> (printed header with its unit, factor from the stored SI value); errors print in mrad
SHOWN_METRICS = {
    "ise": ("ise [rad^2 s]", 1.0), "iae": ("iae [rad s]", 1.0), "itae": ("itae [rad s^2]", 1.0),
    "effort": ("effort [N^2 m^2 s]", 1.0), "rms_err_after_1s": ("rms after 1 s [mrad]", 1e3),
    "max_err_after_1s": ("max after 1 s [mrad]", 1e3), "convergence_time": ("conv [s]", 1.0),
    "peak_tau": ("peak tau_cmd [N m]", 1.0), "rms_tau_after_1s": ("rms tau after 1 s [N m]", 1.0),
    "chattering": ("chatter [N m/s]", 1.0), "chattering_cmd": ("chatter cmd [N m/s]", 1.0),
    "cart_rms_mm": ("cart rms [mm]", 1.0), "cart_peak_mm": ("cart peak [mm]", 1.0),
    "cart_rms_after_1s_mm": ("cart rms after 1 s [mm]", 1.0), "saturated_fraction": ("saturated [-]", 1.0),
}


def shown_metrics(df: pd.DataFrame) -> pd.DataFrame:
    """The metrics table for printing: units in the headers, errors in mrad (files keep SI).

    Parameters
    ----------
    df : pandas.DataFrame
        A table with the columns of `SimResult.metrics` (missing ones are skipped).

    Returns
    -------
    pandas.DataFrame
        A copy with the columns of `SHOWN_METRICS` scaled and renamed to their printed headers.
    """
    out = df.copy()
    for col, (_, f) in SHOWN_METRICS.items():
        if col in out and f != 1.0:
            out[col] = out[col] * f
    return out.rename(columns={c: h for c, (h, _) in SHOWN_METRICS.items()})


CSV_COLUMNS = [
    "t", "theta1", "theta2", "theta3", "theta1_ref", "theta2_ref", "theta3_ref", "err1", "err2", "err3",
    "tau1", "tau2", "tau3", "x", "y", "z", "x_ref", "y_ref", "z_ref", "d1", "d2", "d3",
]


def quadrature_integrand(t, e1, tau, tau_cmd, tau_limit):
    """The integrands of `QUAD_NAMES`, one definition for the continuous and the sampled loop.

    Parameters
    ----------
    t : casadi.SX
        Time, s.
    e1 : casadi.SX
        Joint error (3,), rad.
    tau : casadi.SX
        Applied torque (3,), N m.
    tau_cmd : casadi.SX
        Commanded torque (3,), N m.
    tau_limit : casadi.SX
        Tuning torque limit (3,), N m.

    Returns
    -------
    casadi.SX
        (15,): e1^2, |e1|, t |e1|, tau^2 and max(|tau_cmd| - tau_limit, 0)^2, 3 entries each, in that order.
    """
    excess = ca.fmax(ca.fabs(tau_cmd) - tau_limit, 0.0)
    return ca.vertcat(e1**2, ca.fabs(e1), t * ca.fabs(e1), tau**2, excess**2)


@dataclass
class CostResult:
    """The quadrature costs of one closed-loop run, per joint.

    Parameters
    ----------
    meta : dict
        What ran: controller, scenario and the run's settings.
    tau0 : numpy.ndarray
        Commanded torque at t = 0 (3,), N m.
    ise, iae, itae : numpy.ndarray
        Integrals of e1^2, |e1| and t |e1| (3,), rad^2 s, rad s and rad s^2.
    effort : numpy.ndarray
        Integral of tau^2 (3,), N^2 m^2 s.
    excess : numpy.ndarray
        Integral of the squared excess of |tau_cmd| over the tuning limit (3,), N^2 m^2 s.
    convergence : numpy.ndarray or None, optional
        Convergence time (3,), s, NaN if never (tracked runs only).
    rms_late : numpy.ndarray or None, optional
        RMS of e1 over t >= 1 s (3,), rad (tracked runs only).
    success : bool, optional
        What the solver reported.
    message : str, optional
        The solver's message.
    nsteps, nfev : int or None, optional
        Integrator steps and right-hand-side evaluations (None for the sampled loop).
    warnings : tuple of str, optional
        What the solver printed, with IntegratorOptions(warnings=True).
    """

    meta: dict
    tau0: np.ndarray
    ise: np.ndarray
    iae: np.ndarray
    itae: np.ndarray
    effort: np.ndarray
    excess: np.ndarray
    # with track=True only (tuning): read on the run's own output grid (at most 1 ms apart)
    convergence: np.ndarray | None = None  # (3,) s, NaN: never; the band is `track_band`
    rms_late: np.ndarray | None = None  # (3,) rad, RMS of e1 over t >= 1 s
    # what the solver said (scipy's OdeResult): a failed run raises SimulationError instead
    success: bool = True
    message: str = ""
    nsteps: int | None = None  # integrator steps (None for the fixed-step sampled loop)
    nfev: int | None = None  # right-hand-side evaluations (None for the sampled loop)
    warnings: tuple[str, ...] = ()  # what the solver printed (collected with IntegratorOptions(warnings=True))

    def cost(self, name: str = "ise") -> float:
        """Scalar tracking cost: the sum over joints (docs/conventions.md).

        Parameters
        ----------
        name : {"ise", "iae", "itae"}, optional
            Which integral.

        Returns
        -------
        float
            rad^2 s, rad s or rad s^2.

        Raises
        ------
        InputError
            If `name` is none of the three.
        """
        if name not in ("ise", "iae", "itae"):
            raise InputError(f"cost: unknown {name!r}, expected ise, iae or itae")
        return float(np.sum(getattr(self, name)))

    def to_pandas(self) -> pd.DataFrame:
        """The costs as a table.

        Returns
        -------
        pandas.DataFrame
            One row per joint: controller and scenario (when in `meta`), joint, then the `QUAD_NAMES` columns (SI).
        """
        df = pd.DataFrame({"joint": [1, 2, 3], **{n: getattr(self, n) for n in QUAD_NAMES}})
        for k, v in self.meta.items():
            df.insert(0, k, v) if k in ("controller", "scenario") else None
        return df


@dataclass
class SimResult(CostResult):
    """A closed-loop run with dense output, on top of its `CostResult` fields.

    Parameters
    ----------
    t : numpy.ndarray
        Output grid (N,), s.
    theta, theta_ref : numpy.ndarray
        Joint angle and its reference (N, 3), rad.
    dtheta : numpy.ndarray
        Joint velocity (N, 3), rad/s.
    tau, tau_cmd : numpy.ndarray
        Applied and commanded torque (N, 3), N m.
    p, p_ref : numpy.ndarray
        Platform position and its reference (N, 3), m.
    d : numpy.ndarray
        Joint-torque disturbance (N, 3), N m.
    theta_meas : numpy.ndarray or None, optional
        What the law measured (N, 3), rad (sampled loop only).
    """

    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    theta: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    dtheta: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    theta_ref: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tau: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tau_cmd: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    p: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    p_ref: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    d: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    theta_meas: np.ndarray | None = None  # (N,3) rad, what the law measured (sampled loop only)

    @property
    def err(self) -> np.ndarray:
        """The tracking error e1 = theta - theta_ref (N, 3), rad."""
        return self.theta - self.theta_ref

    def to_pandas(self) -> pd.DataFrame:
        """The time series as a table (SI units).

        Returns
        -------
        pandas.DataFrame
            The `CSV_COLUMNS` of docs/conventions.md, then tau_cmd1..3 and, for a sampled run, theta_meas1..3.
        """
        cols: dict[str, np.ndarray] = {"t": self.t}
        blocks = [("theta", self.theta, "{}{}"), ("theta", self.theta_ref, "{}{}_ref"), ("err", self.err, "{}{}"),
                  ("tau", self.tau, "{}{}")]
        for base, arr, fmt in blocks:
            for j in range(3):
                cols[fmt.format(base, j + 1)] = arr[:, j]
        for j, c in enumerate("xyz"):
            cols[c] = self.p[:, j]
        for j, c in enumerate("xyz"):
            cols[f"{c}_ref"] = self.p_ref[:, j]
        for j in range(3):
            cols[f"d{j + 1}"] = self.d[:, j]
        for j in range(3):
            cols[f"tau_cmd{j + 1}"] = self.tau_cmd[:, j]
        meas = self.theta_meas
        if meas is not None:
            for j in range(3):
                cols[f"theta_meas{j + 1}"] = meas[:, j]
        return pd.DataFrame(cols)

    def motion(self) -> CycleMetrics:
        """The motion metrics per cycle (settle, overshoot, cart_peak; `motion_metrics`) on the run's grid."""
        return motion_metrics(self.t, self.p, self.p_ref, self.meta.get("trajectory"),
                              offset=self.meta.get("soft_start") or 0.0)

    def saturation_fraction(self) -> np.ndarray:
        """The fraction of the grid where |tau_cmd| exceeds the drive's tau_max.

        Returns
        -------
        numpy.ndarray
            (3,), in [0, 1]; zeros when the drive has no limit.
        """
        tmax = self.meta.get("tau_max")
        if tmax is None:
            return np.zeros(3)
        return np.mean(np.abs(self.tau_cmd) > tmax, axis=0)

    def metrics(self) -> pd.DataFrame:
        """Per-joint metrics (docs/conventions.md), in SI units except the cart columns (mm).

        Returns
        -------
        pandas.DataFrame
            One row per joint, with the columns of `SHOWN_METRICS` after controller, scenario and joint. The
            after-1-s columns are NaN for runs shorter than that.
        """
        e = self.err
        late = self.t >= SETTLE_AFTER - 1e-12
        conv, rms_e = tracking(self.t, e)
        cart = np.linalg.norm(self.p - self.p_ref, axis=1)
        nan3 = np.full(3, np.nan)
        if late.sum() > 1:  # runs shorter than 1 s have no settled window
            span = self.t[-1] - self.t[late][0]
            tv = np.sum(np.abs(np.diff(self.tau[late], axis=0)), axis=0) / span
            tv_cmd = np.sum(np.abs(np.diff(self.tau_cmd[late], axis=0)), axis=0) / span
            max_e = np.max(np.abs(e[late]), axis=0)
            rms_tau, cart_late = np.sqrt(np.mean(self.tau[late] ** 2, axis=0)), np.sqrt(np.mean(cart[late] ** 2))
        else:
            tv, tv_cmd, max_e, rms_tau, cart_late = nan3, nan3, nan3, nan3, np.nan
        df = pd.DataFrame({
            "controller": self.meta["controller"],
            "scenario": self.meta["scenario"],
            "joint": [1, 2, 3],
            "ise": self.ise,
            "iae": self.iae,
            "itae": self.itae,
            "effort": self.effort,
            "rms_err_after_1s": rms_e,
            "max_err_after_1s": max_e,
            "convergence_time": conv,
            "peak_tau": np.maximum(np.max(np.abs(self.tau_cmd), axis=0), np.abs(self.tau0)),
            "rms_tau_after_1s": rms_tau,
            "chattering": tv,  # of the applied tau
            "chattering_cmd": tv_cmd,  # of what the law commands
            "cart_rms_mm": 1e3 * np.sqrt(np.mean(cart**2)),
            "cart_peak_mm": 1e3 * np.max(cart),
            "cart_rms_after_1s_mm": 1e3 * cart_late,
            "saturated_fraction": self.saturation_fraction(),
        })
        return df


PLACE_BAND = 1e-4  # m: settled within +-0.1 mm of the place point (the norm of the platform's distance to it)
MOTION_METRICS = ("settle", "overshoot", "cart_peak")  # s, m, m: per cycle of a pick cycle (cart_peak: any path)


@dataclass
class CycleMetrics:
    """The motion metrics of a run, per cycle of a pick cycle (docs/motion.md).

    Parameters
    ----------
    place : numpy.ndarray
        (K,) s, when the reference arrives at the place point in each complete cycle (its dwell ends in the run).
    settle : numpy.ndarray
        (K,) s after that arrival until the platform stays within `PLACE_BAND` of the place point to the end of
        the dwell; NaN: not within the dwell.
    overshoot : numpy.ndarray
        (K,) m, the largest excursion past the place point along the last move's direction during the dwell.
    cart_peak : numpy.ndarray
        (K,) m, the peak Cartesian tracking error |p - p_ref| over each cycle (one entry, the whole run, for a
        path that is not a pick cycle).
    """

    place: np.ndarray
    settle: np.ndarray
    overshoot: np.ndarray
    cart_peak: np.ndarray

    def worst(self) -> dict[str, float]:
        """metric -> the worst cycle's value (settle NaN when a cycle did not settle; NaN with no cycle)."""
        if not len(self.cart_peak):
            return {m: math.nan for m in MOTION_METRICS}
        settle = math.nan if (not len(self.settle) or np.isnan(self.settle).any()) else float(np.max(self.settle))
        over = float(np.max(self.overshoot)) if len(self.overshoot) else math.nan
        return {"settle": settle, "overshoot": over, "cart_peak": float(np.max(self.cart_peak))}

    def to_pandas(self) -> pd.DataFrame:
        """One row per cycle: cycle, place s, settle s, overshoot mm, cart_peak mm."""
        n = len(self.cart_peak)
        pad = lambda a: np.concatenate([a, np.full(n - len(a), np.nan)]) if len(a) < n else a  # noqa: E731
        return pd.DataFrame({"cycle": np.arange(1, n + 1), "place [s]": pad(self.place), "settle [s]": pad(self.settle),
                             "overshoot [mm]": 1e3 * pad(self.overshoot), "cart_peak [mm]": 1e3 * self.cart_peak})


def motion_metrics(t: np.ndarray, p: np.ndarray, p_ref: np.ndarray, path, band: float = PLACE_BAND,
                   offset: float = 0.0) -> CycleMetrics:
    """The motion metrics of a run on the grid t (N,) from the platform position p and its reference (N, 3), m.

    Parameters
    ----------
    t, p, p_ref : numpy.ndarray
        The output grid (s) and the platform's actual and reference positions (m).
    path : PickCycle or other
        The run's trajectory; anything but a PickCycle has no place point (cart_peak over the run only).
    band : float, optional
        m, the settling band.
    offset : float, optional
        s by which the path runs late (a soft start's approach).

    Returns
    -------
    CycleMetrics
    """
    cart = np.linalg.norm(p - p_ref, axis=1)
    if not isinstance(path, PickCycle):
        return CycleMetrics(np.zeros(0), np.zeros(0), np.zeros(0), np.array([float(np.max(cart))]))
    eps = 1e-9
    arrivals = [offset + a for a in path.place_arrivals(float(t[-1]) - offset + eps)]
    lead = offset + path.lead_in.duration
    down = np.asarray(path.arrival.delta)
    direction = down / max(float(np.linalg.norm(down)), 1e-300)  # past the place point: further along the move
    place, settle, over, peak = [], [], [], []
    for k, ta in enumerate(arrivals):
        w = (t >= ta - eps) & (t <= ta + path.dwell + eps)
        d = p[w] - path.place_point
        dist = np.linalg.norm(d, axis=1)
        outside = np.flatnonzero(~(dist <= band))
        tw = t[w]
        if outside.size == 0:
            st = 0.0
        elif outside[-1] + 1 < len(tw):
            st = float(tw[outside[-1] + 1] - ta)
        else:
            st = math.nan
        place.append(ta)
        settle.append(max(st, 0.0) if math.isfinite(st) else st)
        over.append(max(float(np.max(d @ direction)), 0.0))
        c = (t >= lead + k * path.cycle_time - eps) & (t < lead + (k + 1) * path.cycle_time - eps)
        peak.append(float(np.max(cart[c])) if c.any() else math.nan)
    return CycleMetrics(np.array(place), np.array(settle), np.array(over), np.array(peak))


def tracking(t: np.ndarray, e: np.ndarray, band: float = CONVERGENCE_BAND) -> tuple[np.ndarray, np.ndarray]:
    """Convergence time and late RMS per joint; the same numbers in replays and inside tuning trials.

    Parameters
    ----------
    t : numpy.ndarray
        Grid (N,), s.
    e : numpy.ndarray
        Joint error (N, n), rad.
    band : float, optional
        Convergence band, rad.

    Returns
    -------
    conv : numpy.ndarray
        (n,), s, NaN where the error never stays in the band (see `convergence_time`).
    rms : numpy.ndarray
        RMS of e over t >= 1 s (n,), rad; NaN for runs shorter than that.
    """
    conv = np.array([convergence_time(t, e[:, j], band) for j in range(e.shape[1])])
    late = t >= SETTLE_AFTER - 1e-12
    rms = np.sqrt(np.mean(e[late] ** 2, axis=0)) if late.sum() > 1 else np.full(e.shape[1], np.nan)
    return conv, rms


def convergence_time(t: np.ndarray, e: np.ndarray, band: float = CONVERGENCE_BAND) -> float:
    """The earliest grid time after which |e| stays below `band` to the end of the run.

    Parameters
    ----------
    t : numpy.ndarray
        Grid (N,), s.
    e : numpy.ndarray
        Error of one joint (N,), rad; a NaN counts as outside the band.
    band : float, optional
        Convergence band, rad.

    Returns
    -------
    float
        s; NaN if the last sample is outside the band.
    """
    outside = np.flatnonzero(~(np.abs(e) < band))
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    return float(t[last + 1]) if last + 1 < len(t) else float("nan")
