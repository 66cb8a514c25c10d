"""Sampled-data control: the law at a fixed rate, zero-order hold, optional one-sample
delay, and a drive's sensing (noise, encoder quantisation, difference velocity).

Everything runs in the CasADi graph: one sample is an SX Function (measure, control,
hold, then M fixed RK4 substeps of the plant with the quadratures), compiled, and
`mapaccum` iterates it over the horizon with no Python call per sample. The plant
is the reduced model with closed-form forward kinematics (the `ode` formulation);
the plant between samples is not stiff, so RK4 at h <= 1 ms is accurate
(tests: a 20 kHz run approaches the continuous loop within 1e-4 rad).

State carried from sample to sample: plant x = [theta, theta'], 15 quadratures,
the previous measurement, the filtered velocity, the previous command, and the
law's own states xc (none for a static law). xc is updated once per sample by an
explicit Euler step, xc_{k+1} = xc_k + Ts xc'(t_k, measurement_k, xc_k): the
derivative is computed from the sample's measurement, as the law's command is,
and held over the sample, so the step integrates that held derivative exactly
(what a digital controller computes); with a one-sample delay xc is still
updated at every sample, only the command is held one sample longer.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from model.dae import ReducedODE, compiled
from model.disturbances import disturbance
from model.errors import InputError
from model.scenarios import RK4_MAX_STEP, Scenario

from .drive import applied, friction
from .errors import SimulationError
from .layout import DRIVE_BLOCKS, SENSING_BLOCKS
from .results import CONVERGENCE_BAND, QUAD_NAMES, CostResult, SimResult, quadrature_integrand, tracking

H_MAX = RK4_MAX_STEP  # s, the largest RK4 substep
N_Y = 1 + 3 * 9  # outputs per substep: t, theta, dtheta, theta_ref, tau, tau_cmd, p, p_ref, d, theta_meas


class SampledLoop:
    """Built from a ClosedLoop (its law, reference and parameter layout) for one rate and horizon."""

    def __init__(self, loop, rate: float, duration: float) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise InputError(f"sample_rate: expected a positive rate in Hz, got {rate!r}")
        self.loop, self.rate, self.duration = loop, rate, duration
        self.Ts = 1.0 / rate
        self.N = int(round(duration * rate))
        if abs(self.N * self.Ts - duration) > 1e-9 * max(1.0, duration):
            raise InputError(f"duration: {duration} s is not a whole number of samples at {rate:g} Hz")
        self.M = max(1, math.ceil(self.Ts / H_MAX - 1e-9))
        self.h = self.Ts / self.M
        plant = ReducedODE(loop.plant)
        layout, sym, p = loop.layout, loop.symbols, loop.p_sym  # the closed loop's parameters, same layout
        k, q, lim = sym["gains"], sym["disturbance"], sym["tau_limit"]
        dv = layout.pick(sym, DRIVE_BLOCKS)
        delay, qstep, use_diff, alpha = (sym[n] for n, _ in SENSING_BLOCKS)
        n_xc = loop.law.n_state
        X = ca.SX.sym("X", 6 + 15 + 9 + n_xc)
        U = ca.SX.sym("U", 4)  # t_k, noise (3) rad
        x, Q = X[0:6], X[6:21]
        th_prev, v_prev, tau_prev = X[21:24], X[24:27], X[27:30]
        xc = X[30 : 30 + n_xc]
        t_k, noise = U[0], U[1:4]

        theta, dtheta = x[0:3], x[3:6]
        raw = theta + noise
        th_meas = ca.if_else(qstep > 0, qstep * ca.floor(raw / ca.fmax(qstep, 1e-300) + 0.5), raw)
        v_diff = (1 - alpha) * v_prev + alpha * (th_meas - th_prev) / self.Ts
        v_used = ca.if_else(use_diff > 0, v_diff, dtheta)
        tau_now, xc_dot = loop.law.dynamics(t_k, th_meas, v_used, xc, k)
        tau_cmd = ca.if_else(delay > 0, tau_prev, tau_now)  # what the drive holds over this sample

        ref = loop.reference

        def rhs(t, xs):
            th, dth = xs[0:3], xs[3:6]
            tau = applied(tau_cmd, dth, dv)
            xdot = plant.dae(xs, ca.SX(0, 1), tau - friction(dth, dv), disturbance(t, q), dv["phys"])[0]
            e1 = th - ref.joint(t)[0]
            qdot = quadrature_integrand(t, e1, tau, tau_cmd, lim)
            return ca.vertcat(xdot, qdot)

        def row(t, th, dth):
            """One output row: what the plant and the drive do at t with the held command."""
            return ca.vertcat(t, th, dth, ref.joint(t)[0], applied(tau_cmd, dth, dv), tau_cmd,
                              loop.plant.fk(th), ref.cartesian(t)[0], disturbance(t, q), th_meas)

        z = ca.vertcat(x, Q)
        ys = []
        for j in range(self.M):
            t = t_k + j * self.h
            ys.append(row(t, z[0:3], z[3:6]))
            k1 = rhs(t, z)
            k2 = rhs(t + self.h / 2, z + self.h / 2 * k1)
            k3 = rhs(t + self.h / 2, z + self.h / 2 * k2)
            k4 = rhs(t + self.h, z + self.h * k3)
            z = z + self.h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X_next = ca.vertcat(z, th_meas, v_diff, tau_now, xc + self.Ts * xc_dot)
        step = ca.Function("sample_step", [X, U, p], [X_next, ca.vertcat(*ys), tau_now], ["X", "U", "P"],
                           ["X_next", "Y", "tau_now"])
        self.step = compiled(step, loop.options)
        self.sim = self.step.mapaccum("sampled_sim", self.N, [0], [0])
        # the row at t = T: the first row of a sample that starts there (the held command, with or without delay)
        self.final = ca.Function("final_outputs", [X, U, p], [row(t_k, theta, dtheta)])

    def noise(self, scenario: Scenario) -> np.ndarray:
        """(N + 1, 3) rad, seeded; zero without noise."""
        d = scenario.drive
        if d.noise_sigma == 0:
            return np.zeros((self.N + 1, 3))
        return d.noise_sigma * np.random.default_rng(d.noise_seed).standard_normal((self.N + 1, 3))

    def run(self, gains, scenario: Scenario, start: str = "home", dt: float | None = None, tau_limit=None,
            offset=None, track: bool = False, band: float = CONVERGENCE_BAND) -> SimResult | CostResult:
        loop = self.loop
        P = loop.parameters(gains, scenario, tau_limit)
        theta0, dtheta0 = loop.start_pose(start, offset)
        X0 = np.concatenate([theta0, dtheta0, np.zeros(15), theta0, dtheta0, np.zeros(3), loop.law.initial_xc()])
        noise = self.noise(scenario)
        U = np.vstack([np.arange(self.N) * self.Ts, noise[: self.N].T])
        Xs, Ys, tau_now = self.sim(X0, U, P)
        Xs, Ys = np.asarray(Xs), np.asarray(Ys)
        if not np.all(np.isfinite(Xs[:, -1])):
            raise SimulationError(f"{loop.controller} in scenario {scenario.number} from {start}: the sampled-data "
                                  "run diverged (non-finite state)")
        q_end = Xs[6:21, -1]
        tau0 = np.asarray(tau_now)[:, 0]
        meta = loop.meta(scenario, start, self.duration)
        quads = {name: q_end[3 * i : 3 * i + 3] for i, name in enumerate(QUAD_NAMES)}
        quads["message"] = f"{self.N} samples of {self.M} fixed RK4 substeps"
        if dt is None and not track:
            return CostResult(meta=meta, tau0=tau0, **quads)
        Y = Ys.reshape(N_Y, self.M * self.N, order="F")  # columns: every substep in time order
        last = np.asarray(self.final(Xs[:, -1], np.r_[self.N * self.Ts, noise[self.N]], P)).ravel()
        Y = np.hstack([Y, last[:, None]])
        if dt is None:  # tracked: on every substep (h <= 1 ms), from the rows the run made anyway
            conv, rms = tracking(Y[0], (Y[1:4] - Y[7:10]).T, band)
            return CostResult(meta=meta, tau0=tau0, **quads, convergence=conv, rms_late=rms)
        stride = dt / self.h
        if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
            raise InputError(f"--dt: {dt} s must be a multiple of the sampled loop's step {self.h:g} s")
        Y = Y[:, :: int(round(stride))]
        parts = [Y[1 + 3 * i : 4 + 3 * i].T for i in range(9)]
        return SimResult(meta=meta, tau0=tau0, **quads, t=Y[0], theta=parts[0], dtheta=parts[1], theta_ref=parts[2],
                         tau=parts[3], tau_cmd=parts[4], p=parts[5], p_ref=parts[6], d=parts[7], theta_meas=parts[8])

