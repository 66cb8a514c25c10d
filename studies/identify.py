"""`python -m studies.identify`: fit the robot's model to drive logs, for tuning on the fitted robot (docs/identify.md).

The reduced model's inverse dynamics are linear in three base parameters and the joint friction,

    tau = Y_b(theta, theta', theta'') [m_a, m_p, k_g] + diag(theta') v + diag(tanh(theta' / eps)) c,

with m_a = I_ly + m_b L1^2 (kg m^2), m_p = mp + 3 m_b + m_load (kg) and k_g = g L1 (m1/2 + m_b) (N m), v and c
the viscous (N m s/rad) and Coulomb (N m) coefficients per joint: nine parameters. Y_b is the Jacobian of the
model's torque in its mass inputs (`DeltaRobot.reduced_phys`, by CasADi's AD). Angles and torques pass through
one linear-phase low-pass (`--cutoff`), theta' and theta'' are central differences of the filtered angles, and
the Coulomb columns average tanh over the motion within each sample (`filtered`). Weighted least squares (each
joint's rows weighted by its residual variance), with standard errors from a heteroscedasticity- and
autocorrelation-consistent (Newey-West) covariance: the filter and the closed loop make the residuals correlated
in time, which the plain least-squares formula ignores. What they do not cover: the model's own error (what the
filter and the within-sample reconstruction leave), which docs/identify.md measures.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from model.disturbances import DISTURBANCE_KINDS
from model.errors import InputError
from model.params import DeltaParams, write_text_atomic
from model.robot import DeltaRobot
from tuning.cli import ArgumentParser, add_drive_options, drive_overrides, parse_scenario, run_cli
from tuning.paths import check_output_file
from tuning.tables import format_table

LOG_COLUMNS = ("t", "theta1", "theta2", "theta3", "tau1", "tau2", "tau3")  # s, rad, N m
MEASURED = ("theta_meas1", "theta_meas2", "theta_meas3")  # what studies.simulate --csv writes for a sampled run
NAMES = ("m_a", "m_p", "k_g", "viscous1", "viscous2", "viscous3", "coulomb1", "coulomb2", "coulomb3")
UNITS = ("kg m^2", "kg", "N m", "N m s/rad", "N m s/rad", "N m s/rad", "N m", "N m", "N m")
MIN_DURATION = 1.0  # s of log, at least
CUTOFF = 8.0  # Hz, the low-pass on angles and torques
FIR_PERIODS = 3.0  # the filter is this many periods of its cut-off long
SUBSTEPS = 8  # per sample, where the Coulomb term is averaged
V_MIN = 0.1  # rad/s: rows of a joint slower than this are left out of the fit
SKIP = 1.0  # s, the start of each log left out (the start transient from home saturates the drive)
COULOMB_EPS = 0.01  # rad/s, as the plant's Drive.coulomb_eps
RANK_TOL = 1e-8  # relative singular value below which a direction is not identified


class LogError(InputError):
    """A log that cannot be fitted; the message names the file and the row or column."""


# ---------------------------------------------------------------------- logs
@dataclass(frozen=True)
class Log:
    """One drive log: t (N,) s, theta (N, 3) rad (what the drive measured), tau (N, 3) N m (applied)."""

    source: str
    t: np.ndarray
    theta: np.ndarray
    tau: np.ndarray


def parse_columns(text: str | None) -> dict[str, str]:
    """`--columns theta1=q1,tau1=u1`: our name -> the log's."""
    out: dict[str, str] = {}
    for part in filter(None, (text or "").split(",")):
        ours, eq, theirs = part.partition("=")
        if not eq or ours.strip() not in LOG_COLUMNS or not theirs.strip():
            raise InputError(f"--columns: expected NAME=COLUMN pairs with NAME one of {', '.join(LOG_COLUMNS)}, "
                             f"got {part!r}")
        out[ours.strip()] = theirs.strip()
    return out


def read_log(path: str | Path, columns: dict[str, str] | None = None) -> Log:
    """Read a CSV log with a header (other columns ignored). The angles are theta_meas1..3 where the log has them
    (studies.simulate's sensed angles, what a real drive logs) and no `columns` mapping says otherwise, else
    theta1..3. Raises LogError naming the file and the row (2 = the first after the header) or column."""
    path = Path(path)
    try:
        df = pd.read_csv(path, skip_blank_lines=False)  # a blank line keeps its row number (and is refused)
    except FileNotFoundError:
        raise LogError(f"--log: {path}: no such file") from None
    except (OSError, ValueError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise LogError(f"--log: {path}: not a readable CSV ({str(exc).splitlines()[0]})") from None
    names = dict(columns or {})
    if all(m in df.columns for m in MEASURED):
        for j, m in enumerate(MEASURED):
            names.setdefault(f"theta{j + 1}", m)
    for c in LOG_COLUMNS:
        col = names.get(c, c)
        if col not in df.columns:
            raise LogError(f"--log: {path}: missing column {col!r}" + (f" (for {c})" if col != c else "")
                           + f"; expected {', '.join(LOG_COLUMNS)} (--columns maps other names)")
    blank = df.isna().all(axis=1).to_numpy()
    n = len(df) - int(np.argmin(blank[::-1])) if blank.any() and not blank.all() else len(df)
    df = df.iloc[:n]  # blank lines at the end are fine
    data = {}
    for c in LOG_COLUMNS:
        col = names.get(c, c)
        v = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise LogError(f"--log: {path}: row {bad[0] + 2}: column {col!r} is not a finite number")
        data[c] = v
    t = data["t"]
    dec = np.flatnonzero(np.diff(t) <= 0)
    if dec.size:
        raise LogError(f"--log: {path}: row {dec[0] + 3}: t = {t[dec[0] + 1]:g} s does not increase")
    if len(t) < 2 or t[-1] - t[0] < MIN_DURATION:
        raise LogError(f"--log: {path}: {0.0 if len(t) < 2 else t[-1] - t[0]:g} s of log, expected at least "
                       f"{MIN_DURATION:g} s")
    dt = np.diff(t)
    if np.max(np.abs(dt - dt.mean())) > 1e-6 * max(dt.mean(), 1e-12) + 1e-9:
        raise LogError(f"--log: {path}: row {int(np.argmax(np.abs(dt - dt.mean()))) + 3}: the samples are not "
                       "evenly spaced (the filter needs a fixed rate)")
    theta = np.column_stack([data[f"theta{j}"] for j in (1, 2, 3)])
    tau = np.column_stack([data[f"tau{j}"] for j in (1, 2, 3)])
    return Log(str(path), t, theta, tau)


# ---------------------------------------------------------------------- the regression
def lowpass(cutoff: float, h: float, length: float) -> np.ndarray:
    """A linear-phase FIR low-pass: a Blackman-windowed sinc of `length` s (odd taps), cut-off `cutoff` Hz, unit
    DC gain. The Blackman window's stopband (about -74 dB) keeps a chattering torque's kHz content out, where a
    Savitzky-Golay filter's sidelobes (-20 to -30 dB) let a volt of it through."""
    n = max(5, int(round(length / h)) | 1)
    k = np.arange(n) - n // 2
    taps = np.sinc(2 * cutoff * h * k) * np.blackman(n)
    return taps / taps.sum()


def filtered(log: Log, reg: Regressor, phys: np.ndarray, cutoff: float = CUTOFF, skip: float = SKIP,
             coulomb_eps: float = COULOMB_EPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The regression rows of one log: the regressor Y (M, 3, 9), the torque (M, 3) and the filtered velocity
    (M, 3), each through one low-pass (`lowpass`, FIR_PERIODS periods of the cut-off long), with the ends where
    the filter has no full window and the first `skip` s dropped.

    The low-pass is applied after the model, not before: Y is evaluated on the whole motion and then filtered,
    as the torque is. The whole motion is the filtered angle and its central differences plus what the torque's
    high-frequency part drives through the inertia (`ripple`), sampled within each held sample. A loop that
    chatters moves its joints by as much within a sample as the filtered velocity does in a second; the Coulomb
    term averages over that motion and the Coriolis term squares it, which no 1 kHz angle resolves and which
    filtering first would bias. phys: the base parameters (m_a, m_p, k_g) the inertia is taken from."""
    h = float(np.mean(np.diff(log.t)))
    taps = lowpass(cutoff, h, FIR_PERIODS / cutoff)
    n = len(taps)
    if n + 2 > len(log.t):
        raise LogError(f"--log: {log.source}: {len(log.t)} samples, shorter than the {n * h:g}-s filter")

    def lp(x: np.ndarray) -> np.ndarray:  # aligned with x along axis 0; its ends are dropped below
        flat = x.reshape(len(x), -1)
        out = np.column_stack([np.convolve(flat[:, j], taps, mode="same") for j in range(flat.shape[1])])
        return out.reshape(x.shape)

    th, tau = lp(log.theta), lp(log.tau)
    dth, ddth = np.gradient(th, h, axis=0), np.zeros_like(th)
    ddth[1:-1] = (th[2:] - 2 * th[1:-1] + th[:-2]) / h**2
    v0, a = ripple(reg.robot, phys, th, dth, log.tau - tau, h, lp)
    sub = (np.arange(SUBSTEPS) + 0.5) / SUBSTEPS  # within a sample, the torque held (zero-order hold)
    # the model on the filtered motion, which the torque's filter matches (once: a term evaluated on the
    # filtered motion and filtered again would be filtered twice), but the Coulomb columns: the average of
    # tanh over the whole motion within each sample, filtered after, as the torque that it is part of
    Y = reg(th, dth, ddth, coulomb_eps)
    whole = sum(reg.rest(th, dth + v0 + a * s * h, coulomb_eps) for s in sub) / SUBSTEPS  # (Coriolis: not
    # corrected so; the within-sample term made the mass estimates worse on the logs of docs/identify.md)
    Y[:, :, 6:] = lp(whole[:, :, 6:])
    t = log.t
    i = np.arange(len(t))
    # the Coulomb columns are filtered after their inputs were (the angle, the ripple): drop a whole filter length
    keep = (t >= t[0] + skip) & (i > n + 1) & (i < len(t) - n - 1)
    if keep.sum() < 10:
        raise LogError(f"--log: {log.source}: nothing left after the first {skip:g} s and the filter's ends")
    return Y[keep], tau[keep], dth[keep]


def ripple(robot: DeltaRobot, phys: np.ndarray, th: np.ndarray, dth: np.ndarray, tau_hf: np.ndarray, h: float,
           lp) -> tuple[np.ndarray, np.ndarray]:
    """The velocity the torque's high-frequency part tau_hf drives: acceleration a = Mbar(theta)^-1 tau_hf per
    sample (at kHz the inertia dominates gravity and friction), integrated over the held samples and high-passed
    (less its own low-pass) like tau_hf: the velocity at each sample's start (N, 3) rad/s and the acceleration
    (N, 3) rad/s^2 during it."""
    N = len(th)
    p = np.asarray(robot.fk.map(N)(th.T))
    M = np.asarray(robot.reduced_phys.map(N)(th.T, dth.T, p, np.tile(np.asarray(phys, float)[:3, None], (1, N)))[0])
    M = M.reshape(3, N, 3).transpose(1, 0, 2)
    a = np.linalg.solve(M, tau_hf[:, :, None])[:, :, 0]
    v = np.concatenate([np.zeros((1, 3)), np.cumsum(a[:-1] * h, axis=0)])
    return v - lp(v), a


class Regressor:
    """The regressor Y (3, 9) of the nine parameters (module docstring), by AD, in two parts: the inertia's,
    Y_acc(theta, theta'') (linear in theta''), and the rest, Y_rest(theta, theta', eps) (Coriolis, gravity,
    friction: nonlinear in theta')."""

    def __init__(self, robot: DeltaRobot) -> None:
        th, dth, ddth = (ca.SX.sym(n, 3) for n in ("theta", "dtheta", "ddtheta"))
        eps = ca.SX.sym("eps")
        phys = ca.SX.sym("phys", 3)
        p = robot.fk(th)  # the closed form is exact on the working branch
        mbar, cbar, gbar, _ = robot.reduced_phys(th, dth, p, phys)
        zeros = ca.SX.zeros(3, 6)
        acc = ca.horzcat(ca.jacobian(mbar @ ddth, phys), zeros)  # linear in phys
        rest = ca.horzcat(ca.jacobian(cbar + gbar, phys), ca.diag(dth), ca.diag(ca.tanh(dth / eps)))
        self.f_acc = ca.Function("regressor_acc", [th, ddth], [acc])
        self.f_rest = ca.Function("regressor_rest", [th, dth, eps], [rest])
        self.robot = robot

    @staticmethod
    def _blocks(out, M: int) -> np.ndarray:
        return np.asarray(out).reshape(3, M, 9).transpose(1, 0, 2)  # (3, 9 M), the M blocks side by side

    def acc(self, th: np.ndarray, ddth: np.ndarray) -> np.ndarray:
        """(M, 3) each -> (M, 3, 9)."""
        return self._blocks(self.f_acc.map(len(th))(th.T, ddth.T), len(th))

    def rest(self, th: np.ndarray, dth: np.ndarray, eps: float) -> np.ndarray:
        """(M, 3) each -> (M, 3, 9)."""
        return self._blocks(self.f_rest.map(len(th))(th.T, dth.T, eps), len(th))

    def __call__(self, th: np.ndarray, dth: np.ndarray, ddth: np.ndarray, eps: float) -> np.ndarray:
        """Y at (theta, theta', theta''): (M, 3) each -> (M, 3, 9)."""
        return self.acc(th, ddth) + self.rest(th, dth, eps)


def phys_of(params: DeltaParams) -> np.ndarray:
    """The nine parameters of a DeltaParams (its friction included)."""
    return np.concatenate([[params.arm_inertia, params.platform_mass, params.arm_gravity],
                           params.viscous, params.coulomb])


@dataclass
class Fit:
    """The estimate (9,), its standard errors (9,) and covariance, the residual RMS per joint (N m), the
    singular values of the scaled regressor (a rank-deficient one is refused: `fit` names its directions) and
    the samples fitted."""

    estimate: np.ndarray
    stderr: np.ndarray
    cov: np.ndarray
    residual_rms: np.ndarray
    singular: np.ndarray
    samples: int
    bias: np.ndarray | None = None  # subtracted by `bootstrap` (None: not bootstrapped)

    def to_pandas(self) -> pd.DataFrame:
        return pd.DataFrame({"parameter": NAMES, "unit": UNITS, "estimate": self.estimate, "stderr": self.stderr,
                             "rel stderr [%]": 100 * self.stderr / np.maximum(np.abs(self.estimate), 1e-300)})


def stack(logs: list[Log], reg: Regressor, phys: np.ndarray, cutoff: float = CUTOFF, skip: float = SKIP,
          v_min: float = V_MIN,
          coulomb_eps: float = COULOMB_EPS) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """The regression rows of every log: X (3 M, 9) joint-major per sample, y (3 M,), a mask (3 M,) of the rows
    whose joint moves faster than v_min (near a velocity reversal the Coulomb term of the filtered signals is not
    the filtered Coulomb term), and the samples per log."""
    Xs, ys, ms, sizes = [], [], [], []
    for log in logs:
        Y, tau, dth = filtered(log, reg, phys, cutoff, skip, coulomb_eps)
        Xs.append(Y.reshape(-1, 9))
        ys.append(tau.reshape(-1))
        ms.append((np.abs(dth) >= v_min).reshape(-1))
        sizes.append(len(tau))
    return np.vstack(Xs), np.concatenate(ys), np.concatenate(ms), sizes


def newey_west(Xw: np.ndarray, e: np.ndarray, sizes: list[int], lags: int) -> np.ndarray:
    """sum over logs of the HAC 'meat' S = sum_l w_l (G_l' G_0 + G_0' G_l) with G the per-sample scores
    (the three joints' rows of one sample summed), Bartlett weights w_l = 1 - l / (lags + 1)."""
    k = Xw.shape[1]
    S = np.zeros((k, k))
    start = 0
    for n in sizes:
        G = (Xw[3 * start:3 * (start + n)] * e[3 * start:3 * (start + n), None]).reshape(n, 3, k).sum(axis=1)
        S += G.T @ G
        for lag in range(1, min(lags, n - 1) + 1):
            w = 1.0 - lag / (lags + 1.0)
            C = G[lag:].T @ G[:-lag]
            S += w * (C + C.T)
        start += n
    return S


def fit(logs: list[Log], robot: DeltaRobot | None = None, cutoff: float = CUTOFF, skip: float = SKIP,
        coulomb_eps: float = COULOMB_EPS, v_min: float = V_MIN) -> Fit:
    """Weighted least squares of the nine parameters on the logs (module docstring), in two passes: the
    within-sample velocity of the Coulomb column (`filtered`) takes the inertia from the robot's own parameters,
    then from the first pass's estimate.

    Raises
    ------
    LogError
        No excitation: the regressor's scaled columns are rank deficient (naming the directions).
    """
    robot = robot or DeltaRobot()
    reg = Regressor(robot)
    phys = robot.phys_vector()
    for _ in range(2):
        X, y, mask, sizes = stack(logs, reg, phys, cutoff, skip, v_min, coulomb_eps)
        f = _wls(X, y, mask, sizes, lags=int(math.ceil(2 * FIR_PERIODS / cutoff / float(np.mean(np.diff(
            logs[0].t))))))  # the filter's memory, twice
        phys = f.estimate[:3]
    return f


def _wls(X: np.ndarray, y: np.ndarray, mask: np.ndarray, sizes: list[int], lags: int) -> Fit:
    scale = np.linalg.norm(X[mask], axis=0) if mask.any() else np.zeros(X.shape[1])
    if np.any(scale == 0):
        zero = [NAMES[i] for i in np.flatnonzero(scale == 0)]
        raise LogError(f"--log: no excitation: the logs do not move {', '.join(zero)} at all (a rank-deficient "
                       "regressor)")
    Xs = X / scale
    sv, Vt = np.linalg.svd(Xs[mask], full_matrices=False)[1:]
    weak = sv < RANK_TOL * sv[0]
    if weak.any():
        dirs = Vt[weak]
        what = "; ".join(" + ".join(f"{d[i]:.2g} {NAMES[i]}" for i in np.argsort(-np.abs(d))[:3]) for d in dirs)
        raise LogError(f"--log: no excitation: the regressor is rank deficient (cond {sv[0] / sv[-1]:.3g}); the "
                       f"logs cannot separate {what}")
    w = mask.astype(float)
    for _ in range(2):  # weights: each joint's residual variance
        sw = np.sqrt(w)
        beta, *_ = np.linalg.lstsq(Xs * sw[:, None], y * sw, rcond=None)
        e = y - Xs @ beta
        var = np.array([np.mean(e[j::3][mask[j::3]] ** 2) for j in range(3)])
        w = mask * np.tile(1.0 / np.maximum(var, 1e-300), len(y) // 3)
    sw = np.sqrt(w)
    Xw = Xs * sw[:, None]
    beta, *_ = np.linalg.lstsq(Xw, y * sw, rcond=None)
    e = (y - Xs @ beta) * sw
    bread = np.linalg.inv(Xw.T @ Xw)
    cov_s = bread @ newey_west(Xw, e, sizes, lags) @ bread
    est = beta / scale
    cov = cov_s / np.outer(scale, scale)
    res = y - X @ est
    rms = np.array([math.sqrt(np.mean(res[j::3][mask[j::3]] ** 2)) for j in range(3)])
    return Fit(est, np.sqrt(np.diag(cov)), cov, rms, sv, len(y) // 3)


def torque_residual(log: Log, theta9: np.ndarray, robot: DeltaRobot | None = None, cutoff: float = CUTOFF,
                    skip: float = SKIP, coulomb_eps: float = COULOMB_EPS) -> np.ndarray:
    """RMS per joint (N m) of the filtered logged torque minus the inverse dynamics of the nine parameters theta9
    (their own inertia drives the Coulomb column's within-sample velocity)."""
    reg = Regressor(robot or DeltaRobot())
    X, y, mask, _ = stack([log], reg, np.asarray(theta9)[:3], cutoff, skip, V_MIN, coulomb_eps)
    r = y - X @ theta9
    return np.array([math.sqrt(np.mean(r[j::3][mask[j::3]] ** 2)) for j in range(3)])


@dataclass(frozen=True)
class LogLoop:
    """The closed loop that made a log, for replaying it on a model: the law and its gains (None: defaults), the
    scenario (its drive and sensing), the path, and the law's own model (the prior: what the drive's controller
    was built on)."""

    controller: str = "bsmc"
    gains: object = None
    scenario: object = None  # a Scenario
    trajectory: object = "figure8"
    nominal: DeltaParams | None = None

    def log(self, plant: DeltaParams, duration: float, dt: float, noise_seed: int) -> Log:
        """A log of this loop on `plant`: the sensed angles (the plant's where the loop senses none) and the
        applied torques, on the grid 0, dt, ..., duration."""
        from controllers import simulate

        sc = dataclasses.replace(self.scenario, drive=self.scenario.drive.replace(noise_seed=noise_seed))
        r = simulate(self.controller, self.gains, sc, duration=duration, dt=dt, params=plant, nominal=self.nominal,
                     settings=sc.settings.replace(formulation="ode", trajectory=self.trajectory))
        return Log(f"bootstrap {noise_seed}", r.t, r.theta if r.theta_meas is None else r.theta_meas, r.tau)


def bootstrap(f: Fit, logs: list[Log], prior: DeltaParams, loop: LogLoop, k: int, robot: DeltaRobot | None = None,
              cutoff: float = CUTOFF, skip: float = SKIP, coulomb_eps: float = COULOMB_EPS,
              seed: int = 1000) -> Fit:
    """A parametric bootstrap of the fit: k logs of `loop` on the fitted robot (new noise seeds), each fitted as
    the logs were. Their mean minus the fitted robot's parameters is the method's own bias (what the filter, the
    within-sample reconstruction and the noise in the regressor leave), which is subtracted; their spread, with
    the bias's own uncertainty, is added to the standard errors. This is what makes the 2-sigma intervals
    calibrated (docs/identify.md); it assumes the loop is the one that ran."""
    truth = fitted_params(f.estimate, prior)
    truth_of = phys_of(truth)
    refits = []
    for i in range(k):
        sims = []
        for j, log in enumerate(logs):
            h = float(np.mean(np.diff(log.t)))
            T = math.floor((log.t[-1] - log.t[0]) / h + 1e-9) * h
            sims.append(loop.log(truth, T, h, seed + 100 * j + i))
        refits.append(fit(sims, robot, cutoff, skip, coulomb_eps).estimate)
    R = np.array(refits)
    bias = R.mean(axis=0) - truth_of
    spread = R.var(axis=0, ddof=1) if k > 1 else np.zeros_like(truth_of)
    # the estimator's spread as the refits show it (the HAC formula, which assumes an unbiased method, overstated
    # it by about 1.5x on the logs of docs/identify.md), and the uncertainty of the bias's estimate
    cov = np.diag(spread * (1.0 + 1.0 / k)) if k > 1 else f.cov
    return dataclasses.replace(f, estimate=f.estimate - bias, stderr=np.sqrt(np.diag(cov)), cov=cov, bias=bias)


def fitted_params(est: np.ndarray, prior: DeltaParams) -> DeltaParams:
    """A DeltaParams with the fitted base parameters and friction: the geometry and the forearm mass m2 from the
    prior (the logs cannot separate m2 from the others), then I_ly, mp and m1 solved from m_a, m_p and k_g; the
    payload is part of mp (m_load 0). Raises InputError when a solved mass or inertia is not positive."""
    m_b = prior.m_b
    I_ly = est[0] - m_b * prior.L1**2
    mp = est[1] - 3 * m_b
    m1 = 2 * (est[2] / (prior.g * prior.L1) - m_b)
    for name, v in (("I_ly", I_ly), ("mp", mp), ("m1", m1)):
        if not v > 0:
            raise InputError(f"fit: {name} = {v:.4g} from the fitted base parameters is not positive (the prior's "
                             f"m2 = {prior.m2:g} kg does not fit these logs; give a --params prior closer to the "
                             "robot)")
    fr = [max(float(x), 0.0) for x in est[3:]]  # a negative friction estimate within its error: none
    return prior.replace(I_ly=float(I_ly), mp=float(mp), m1=float(m1), m_load=0.0, viscous=tuple(fr[:3]),
                         coulomb=tuple(fr[3:]))


# ---------------------------------------------------------------------- the command
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.identify", description=__doc__.splitlines()[0])
    ap.add_argument("--log", action="append", required=True, metavar="FILE.csv",
                    help="a drive log with columns t, theta1..3 (measured, rad), tau1..3 (applied, N m); "
                         "repeatable. A studies.simulate --csv log's sensed theta_meas1..3 are used where present")
    ap.add_argument("--columns", default=None, metavar="NAME=COLUMN,...",
                    help="other column names, e.g. theta1=q1,tau1=u1")
    ap.add_argument("--out", required=True, metavar="FILE.yaml", help="the fitted robot, as --params reads it")
    ap.add_argument("--params", default=None, metavar="FILE.yaml",
                    help="the prior: geometry and the forearm mass m2, which the logs cannot separate (default: the "
                         "paper's robot)")
    ap.add_argument("--cutoff", type=float, default=CUTOFF, metavar="HZ",
                    help="the low-pass on angles and torques, Hz (a Blackman-windowed sinc, "
                         f"{FIR_PERIODS:g} periods long)")
    ap.add_argument("--skip", type=float, default=SKIP, metavar="S",
                    help="s left out at the start of each log (a start from home saturates the drive)")
    ap.add_argument("--coulomb-eps", type=float, default=COULOMB_EPS, metavar="RAD_S",
                    help="rad/s, the tanh smoothing of Coulomb friction (as the plant's)")
    ap.add_argument("--validate", default=None, metavar="FILE.csv",
                    help="a held-out log: print the inverse-dynamics torque residual on it, and a closed-loop replay "
                         "of --controller on --trajectory on the fitted model against its angles")
    ap.add_argument("--compare-params", default=None, metavar="FILE.yaml",
                    help="with --validate: also the torque residual these parameters give on the held-out log")
    ap.add_argument("--bootstrap", type=int, default=0, metavar="K",
                    help="correct the fit's own bias and calibrate its standard errors by K simulated logs of the "
                         "logs' loop on the fitted robot (about 2.5 s each; needs the loop's flags below; 0: off)")
    g = ap.add_argument_group("the loop that made the logs (for --bootstrap and the closed-loop replay of "
                              "--validate); the law's model is the prior, --params")
    g.add_argument("--controller", default="bsmc", help="the law that ran (its default gains, or --gains)")
    g.add_argument("--gains", default=None, metavar="FILE.yaml", help="the gains that ran")
    g.add_argument("--trajectory", default="figure8", help="the reference of the --log files")
    g.add_argument("--validate-trajectory", default="circle", help="the reference of the --validate log")
    g.add_argument("--scenario", type=parse_scenario, default=None,
                   help="the scenario whose drive and sampling ran (its drive flags below replace its own); needed "
                        "by --bootstrap and --validate")
    g.add_argument("--disturbance", default="scenario", choices=("scenario",) + DISTURBANCE_KINDS,
                   help="the joint-torque disturbance that acted (scenario: the scenario's own)")
    add_drive_options(ap)
    a = ap.parse_args(argv)
    check_output_file(a.out, "--out")
    for name in ("cutoff", "skip", "coulomb_eps"):
        v = getattr(a, name)
        if not (math.isfinite(v) and (v > 0 or (name == "skip" and v == 0))):
            raise InputError(f"--{name.replace('_', '-')}: expected a positive number, got {v!r}")
    prior = DeltaParams.from_yaml(a.params) if a.params else DeltaParams()
    cols = parse_columns(a.columns)
    logs = [read_log(p, cols) for p in a.log]
    held = read_log(a.validate, cols) if a.validate else None
    compare = DeltaParams.from_yaml(a.compare_params) if a.compare_params else None
    robot = DeltaRobot(prior)
    if a.bootstrap < 0 or a.bootstrap == 1:
        raise InputError(f"--bootstrap: expected K >= 2 simulated logs (a spread needs two), or 0, got {a.bootstrap}")
    if (a.bootstrap or a.validate) and a.scenario is None:
        raise InputError("--scenario: --bootstrap and --validate replay the loop that made the logs: give its "
                         "scenario, and --controller, --gains, --trajectory, --disturbance and drive flags where "
                         "they are not the defaults")
    loop = log_loop(a, prior) if a.scenario is not None else None
    f = fit(logs, robot, a.cutoff, a.skip, a.coulomb_eps)
    if a.bootstrap:
        f = bootstrap(f, logs, prior, loop, a.bootstrap, robot, a.cutoff, a.skip, a.coulomb_eps)
    fitted = fitted_params(f.estimate, prior)
    print(f"{len(logs)} log(s), {f.samples} filtered samples ({a.cutoff:g} Hz low-pass, the first {a.skip:g} s "
          "left out); the nine parameters that the logs identify (docs/identify.md), with their standard errors:")
    tbl = f.to_pandas()
    tbl["prior"] = phys_of(prior)
    print(format_table(tbl.assign(**{k: tbl[k].map(lambda v: f"{v:.5g}") for k in ("estimate", "stderr", "prior")},
                                  **{"rel stderr [%]": tbl["rel stderr [%]"].map(lambda v: f"{v:.3g}")})))
    print("not identified apart (fixed from the prior, m2 = "
          f"{prior.m2:g} kg): m1 against m_b in k_g, I_ly against m_b in m_a, mp against m_load and m_b in m_p")
    print(f"residual RMS per joint [N m]: {', '.join(f'{v:.4g}' for v in f.residual_rms)}")
    if f.bias is not None:
        print(f"bootstrap ({a.bootstrap} simulated logs of {a.controller} on {a.trajectory} in scenario {a.scenario}, "
              f"disturbance {a.disturbance}, on the fitted robot): the fit's own bias, "
              "subtracted, in % of each estimate: " + ", ".join(f"{n} {100 * b / e:+.3g}" for n, b, e in
                                                               zip(NAMES, f.bias, f.estimate)))
    else:
        print("standard errors without --bootstrap: the noise's only, not the method's own bias (docs/identify.md)")
    print(f"condition of the scaled regressor: {f.singular[0] / f.singular[-1]:.3g}")
    if held is not None:
        rows = [("fitted", torque_residual(held, f.estimate, robot, a.cutoff, a.skip, a.coulomb_eps)),
                ("prior", torque_residual(held, phys_of(prior), robot, a.cutoff, a.skip, a.coulomb_eps))]
        if compare is not None:
            rows.append((Path(a.compare_params).name, torque_residual(held, phys_of(compare), robot, a.cutoff,
                                                                      a.skip, a.coulomb_eps)))
        print(f"validation on {a.validate}: inverse-dynamics torque residual RMS [N m]")
        print(format_table(pd.DataFrame([{"model": n, "joint 1": f"{r[0]:.4g}", "joint 2": f"{r[1]:.4g}",
                                          "joint 3": f"{r[2]:.4g}", "mean": f"{np.mean(r):.4g}"}
                                         for n, r in rows])))
        print(closed_loop_line(held, fitted, loop, a))
    header = "".join(f"# {n} = {e:.6g} +- {s:.2g} {u} (1 sigma)\n" for n, e, s, u in
                     zip(NAMES, f.estimate, f.stderr, UNITS))
    import yaml

    write_text_atomic(Path(a.out), "# fitted by python -m studies.identify from " + ", ".join(a.log) + "\n"
                      + header + yaml.safe_dump(fitted.to_dict(), sort_keys=False))
    print(f"fitted robot: {a.out}")
    return 0


def log_loop(a, prior: DeltaParams) -> LogLoop:
    """The loop the flags describe (the law's model: the prior)."""
    from model.scenarios import get_scenario
    from model.trajectories import resolve_trajectory
    from tuning.gains_io import load_gains

    gains = load_gains(a.gains, controller=a.controller).gains if a.gains else None
    return LogLoop(a.controller, gains, get_scenario(a.scenario, a.disturbance, **drive_overrides(a)),
                   resolve_trajectory(a.trajectory, "--trajectory"), prior)


def closed_loop_line(held: Log, fitted: DeltaParams, loop: LogLoop, a) -> str:
    """The held-out log's controller and reference replayed on the fitted model, against the log's angles."""
    from model.trajectories import resolve_trajectory

    loop = dataclasses.replace(loop, trajectory=resolve_trajectory(a.validate_trajectory, "--validate-trajectory"))
    h = float(np.mean(np.diff(held.t)))
    T = math.floor((held.t[-1] - held.t[0]) / h + 1e-9) * h
    sc = loop.scenario
    from controllers import simulate

    r = simulate(loop.controller, loop.gains, sc, duration=T, dt=h, params=fitted, nominal=loop.nominal,
                 settings=sc.settings.replace(formulation="ode", trajectory=loop.trajectory))
    th = np.column_stack([np.interp(held.t - held.t[0], r.t, r.theta[:, j]) for j in range(3)])
    late = held.t - held.t[0] >= a.skip  # as the fit: without the start
    d = (th - held.theta)[late]
    return (f"closed-loop replay ({loop.controller}, {a.validate_trajectory}, scenario {a.scenario}, its law on the "
            f"prior's model, the plant the fitted robot) against the held-out angles after {a.skip:g} s: RMS "
            f"{', '.join(f'{1e3 * v:.4g}' for v in np.sqrt(np.mean(d**2, 0)))} mrad, max "
            f"{1e3 * np.max(np.abs(d)):.4g} mrad")


if __name__ == "__main__":
    sys.exit(run_cli(main))
