"""Sampled-data control: the law at a fixed rate, zero-order hold, optional one-sample
delay, and a drive's sensing (noise, encoder quantisation, difference velocity).

Everything runs in the CasADi graph: one sample is an SX Function (measure, control,
hold, then M fixed RK4 substeps of the plant with the quadratures), compiled, and
`mapaccum` iterates it over the horizon with no Python call per sample. The plant
is the reduced model with closed-form forward kinematics (the `ode` formulation);
the plant between samples is not stiff, so RK4 at h <= 1 ms is accurate
(tests: a 20 kHz run approaches the continuous loop within 1e-4 rad).

The law, the reference, the robots and the parameter vector are those of the
`LoopGraph` (controllers/graph.py) that the continuous loop of the same settings
builds on. State carried from sample to sample (`SampledLoop.states`, by name):
plant x = [theta, theta'], the 15 quadratures, the previous measurement, the
filtered velocity, the previous command, and the law's own states xc (none for a
static law). xc is updated once per sample by an explicit Euler step,
xc_{k+1} = xc_k + Ts xc'(t_k, measurement_k, xc_k): the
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
from model.errors import InputError
from model.scenarios import RK4_MAX_STEP, Scenario

from .errors import SimulationError
from .graph import LoopGraph
from .layout import VectorLayout
from .results import CONVERGENCE_BAND, QUAD_NAMES, CostResult, SimResult, tracking

H_MAX = RK4_MAX_STEP  # s, the largest RK4 substep
N_QUAD = 3 * len(QUAD_NAMES)
# what a sample carries besides the plant's states and the law's own (LoopGraph.state_layout)
CARRIED = (
    ("quad", N_QUAD),  # the quadratures, integrated with the plant by RK4
    ("theta_meas", 3),  # rad, the previous sample's measurement
    ("v_filtered", 3),  # rad/s, the filtered difference velocity
    ("tau_cmd", 3),  # N m, the previous sample's command (held over this one with a delay)
)
# one output row per substep
ROWS = VectorLayout((("t", 1), ("theta", 3), ("dtheta", 3), ("theta_ref", 3), ("tau", 3), ("tau_cmd", 3),
                     ("p", 3), ("p_ref", 3), ("d", 3), ("theta_meas", 3)))
N_Y = ROWS.size  # outputs per substep


class SampledLoop:
    """The sampled-data loop of a LoopGraph (its law, reference and parameter layout) for one rate and horizon.

    Parameters
    ----------
    graph : LoopGraph
        The controller's graph, shared with the continuous loop of the same settings (`ClosedLoop.graph`).
    rate : float
        Hz, the law's sample rate.
    duration : float
        s, a whole number of samples.
    law : casadi.Function, optional
        A law to run in place of the graph's own, with the signature of `Controller.dynamics`
        ((t, theta, dtheta, xc, k) -> (tau, xc_dot), k the graph's gains block), e.g. the compiled C of
        studies.codegen through `casadi.external` (`studies.codegen.loop_law`). The sample step then runs
        interpreted: a JIT-compiled step would not link the library the law calls.

    Raises
    ------
    InputError
        A rate that is not positive and finite, a duration that is not a whole number of samples, or a law whose
        inputs or outputs have other sizes than the graph's law.
    """

    def __init__(self, graph: LoopGraph, rate: float, duration: float, law: ca.Function | None = None) -> None:
        if not (math.isfinite(rate) and rate > 0):
            raise InputError(f"sample_rate: expected a positive rate in Hz, got {rate!r}")
        if law is not None:
            own = graph.law.dynamics
            shapes = [(f.n_in(), f.n_out(), [f.size_in(i) for i in range(f.n_in())],
                       [f.size_out(j) for j in range(f.n_out())]) for f in (own, law)]
            if shapes[0] != shapes[1]:
                raise InputError(f"law: {law.name()} has the inputs and outputs {shapes[1][2]} -> {shapes[1][3]}, "
                                 f"expected those of {own.name()}: {shapes[0][2]} -> {shapes[0][3]}")
        self.law = law
        self.graph, self.rate, self.duration = graph, rate, duration
        self.Ts = 1.0 / rate
        self.N = int(round(duration * rate))
        if abs(self.N * self.Ts - duration) > 1e-9 * max(1.0, duration):
            raise InputError(f"duration: {duration} s is not a whole number of samples at {rate:g} Hz")
        self.M = max(1, math.ceil(self.Ts / H_MAX - 1e-9))
        self.h = self.Ts / self.M
        plant = self.form = ReducedODE(graph.plant)
        self.states = S = graph.state_layout(plant.nx, CARRIED)  # the sample's state X
        rk4 = VectorLayout((("plant", plant.nx), ("quad", N_QUAD)))  # what RK4 integrates between samples
        p, sensing = graph.p, graph.sensing
        delay, qstep, use_diff, alpha = (sensing[n] for n in ("delay", "quant_step", "difference_velocity",
                                                              "filter_alpha"))
        X = ca.SX.sym("X", S.size)
        U = ca.SX.sym("U", 4)  # t_k, noise (3) rad
        now = S.split(X)
        t_k, noise = U[0], U[1:4]

        theta, dtheta = plant.joints(now["plant"])
        raw = theta + noise
        th_meas = ca.if_else(qstep > 0, qstep * ca.floor(raw / ca.fmax(qstep, 1e-300) + 0.5), raw)
        v_diff = (1 - alpha) * now["v_filtered"] + alpha * (th_meas - now["theta_meas"]) / self.Ts
        v_used = ca.if_else(use_diff > 0, v_diff, dtheta)
        tau_now, xc_dot = graph.command(t_k, th_meas, v_used, now["xc"], law)
        tau_cmd = ca.if_else(delay > 0, now["tau_cmd"], tau_now)  # what the drive holds over this sample

        ref = graph.reference

        def rhs(t, zs):
            parts = rk4.split(zs)
            th, dth = plant.joints(parts["plant"])
            tau, _, xdot, _ = graph.plant_dynamics(plant, t, parts["plant"], ca.SX(0, 1), dth, tau_cmd)
            qdot = graph.costs(t, th, tau, tau_cmd)[1]
            return rk4.join({"plant": xdot, "quad": qdot})

        def row(t, th, dth):
            """One output row: what the plant and the drive do at t with the held command."""
            return ROWS.join({
                "t": t, "theta": th, "dtheta": dth, "theta_ref": ref.joint(t)[0],
                "tau": graph.applied(tau_cmd, dth), "tau_cmd": tau_cmd, "p": graph.plant.fk(th),
                "p_ref": ref.cartesian(t)[0], "d": graph.disturbance(t), "theta_meas": th_meas,
            })

        z = rk4.join({"plant": now["plant"], "quad": now["quad"]})
        ys = []
        for j in range(self.M):
            t = t_k + j * self.h
            ys.append(row(t, *plant.joints(rk4.split(z)["plant"])))
            k1 = rhs(t, z)
            k2 = rhs(t + self.h / 2, z + self.h / 2 * k1)
            k3 = rhs(t + self.h / 2, z + self.h / 2 * k2)
            k4 = rhs(t + self.h, z + self.h * k3)
            z = z + self.h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X_next = S.join({**rk4.split(z), "theta_meas": th_meas, "v_filtered": v_diff, "tau_cmd": tau_now,
                         "xc": now["xc"] + self.Ts * xc_dot})
        step = ca.Function("sample_step", [X, U, p], [X_next, ca.vertcat(*ys), tau_now], ["X", "U", "P"],
                           ["X_next", "Y", "tau_now"])
        self.step = compiled(step, graph.options) if law is None else step  # an injected law: interpreted
        self.sim = self.step.mapaccum("sampled_sim", self.N, [0], [0])
        # the row at t = T: the first row of a sample that starts there (the held command, with or without delay)
        self.final = ca.Function("final_outputs", [X, U, p], [row(t_k, theta, dtheta)])

    def noise(self, scenario: Scenario) -> np.ndarray:
        """(N + 1, 3) rad, seeded; zero without noise."""
        d = scenario.drive
        if d.noise_sigma == 0:
            return np.zeros((self.N + 1, 3))
        return d.noise_sigma * np.random.default_rng(d.noise_seed).standard_normal((self.N + 1, 3))

    def initial_state(self, start: str, offset=None) -> np.ndarray:
        """X0: the start pose at rest or on the reference, no quadrature yet, the first measurement taken as the
        previous one (and theta'0 as the filtered velocity), no command yet, the law's xc(0)."""
        theta0, dtheta0 = self.graph.start_pose(start, offset)
        return self.states.pack({"plant": self.form.initial(theta0, dtheta0)[0], "quad": 0.0, "theta_meas": theta0,
                                 "v_filtered": dtheta0, "tau_cmd": 0.0, "xc": self.graph.law.initial_xc()})

    def run(self, gains, scenario: Scenario, start: str = "home", dt: float | None = None, tau_limit=None,
            offset=None, track: bool = False, band: float = CONVERGENCE_BAND) -> SimResult | CostResult:
        """One run from `start` (see `ClosedLoop.run`): costs only when dt is None (with track, also the convergence
        time and late RMS from every substep), else the outputs every dt (a multiple of the substep `h`).

        Raises
        ------
        SimulationError
            The run diverged (a non-finite state).
        InputError
            dt is not a multiple of the substep.
        """
        graph = self.graph
        P = graph.parameters(gains, scenario, tau_limit)
        X0 = self.initial_state(start, offset)
        noise = self.noise(scenario)
        U = np.vstack([np.arange(self.N) * self.Ts, noise[: self.N].T])
        Xs, Ys, tau_now = self.sim(X0, U, P)
        Xs, Ys = np.asarray(Xs), np.asarray(Ys)
        if not np.all(np.isfinite(Xs[:, -1])):
            raise SimulationError(f"{graph.name} in scenario {scenario.number} from {start}: the sampled-data "
                                  "run diverged (non-finite state)")
        q_end = self.states.split(Xs[:, -1])["quad"]
        tau0 = np.asarray(tau_now)[:, 0]
        meta = graph.meta(scenario, start, self.duration)
        quads = {name: q_end[3 * i : 3 * i + 3] for i, name in enumerate(QUAD_NAMES)}
        quads["message"] = f"{self.N} samples of {self.M} fixed RK4 substeps"
        if dt is None and not track:
            return CostResult(meta=meta, tau0=tau0, **quads)
        Y = Ys.reshape(N_Y, self.M * self.N, order="F")  # columns: every substep in time order
        last = np.asarray(self.final(Xs[:, -1], np.r_[self.N * self.Ts, noise[self.N]], P)).ravel()
        Y = np.hstack([Y, last[:, None]])
        if dt is None:  # tracked: on every substep (h <= 1 ms), from the rows the run made anyway
            rows = ROWS.split(Y)
            conv, rms = tracking(rows["t"][0], (rows["theta"] - rows["theta_ref"]).T, band)
            return CostResult(meta=meta, tau0=tau0, **quads, convergence=conv, rms_late=rms)
        stride = dt / self.h
        if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
            raise InputError(f"--dt: {dt} s must be a multiple of the sampled loop's step {self.h:g} s")
        rows = {name: v.T for name, v in ROWS.split(Y[:, :: int(round(stride))]).items()}  # (n, 3) each
        rows["t"] = rows["t"][:, 0]
        return SimResult(meta=meta, tau0=tau0, **quads, **rows)
