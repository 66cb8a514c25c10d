"""Plant DAE + control law + reference + disturbance as one IDAS integrator.

Built once per (controller, formulation, trajectory, model pair): gains,
disturbance parameters and torque limits are integrator parameters, so a new
gain set or scenario costs one integrator call and no rebuild. Costs are
quadrature states, so a tuning run needs no dense output.

Thread safety: a CasADi integrator must not be called from two threads at
once. A `ClosedLoop` holds its integrators; give each thread or process its own
`ClosedLoop` (processes are the safe default for parallel trials).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from model import DeltaParams, DeltaRobot
from model.dae import IntegratorOptions, compiled, make_formulation, make_integrator
from model.errors import InputError, check_horizon
from model.interrupt import interruptible
from model.scenarios import LoopSettings, Scenario, get_scenario
from model.trajectories import Reference

from .base import Controller, Gains
from .drive import BIG
from .errors import SimulationError
from .graph import DEFAULT_OPTIONS, START_POSES, LoopGraph
from .layout import ParamLayout, VectorLayout
from .results import CONVERGENCE_BAND, QUAD_NAMES, SETTLE_AFTER, CostResult, SimResult
from .sampled import SampledLoop

__all__ = ["DEFAULT_OPTIONS", "SHARED_LOOPS", "START_POSES", "TRACK_DT", "ClosedLoop", "SimulationError",
           "shared_loop", "simulate", "solver_warnings"]

TRACK_DT = 1e-3  # s, the output grid of a tracked cost run (convergence time and RMS, as a 1 ms replay reads them)


def solver_warnings(text: str) -> tuple[str, ...]:
    """The messages SUNDIALS printed during a call, one per entry (its messages start with "At t = ..."
    or name the solver), without blank lines."""
    return tuple(line.strip() for line in text.splitlines() if line.strip())


@dataclass
class ClosedLoop:
    """The closed loop for one controller, built once for its settings.

    controller: a name of controllers.CONTROLLERS (pd | bsp | bsmc | bsmc-lyap | ctc | stsmc) or a Controller
    subclass, registered or not (the loop keeps its name in `controller`, the class in `controller_cls`); settings:
    what shapes the graph (LoopSettings: formulation, trajectory, sampling, soft start, integrator
    options); a loop with a sample rate runs the sampled-data loop, one without it the continuous one.
    params: the plant's DeltaParams; nominal: the controller's model (the plant's if None);
    controller_options: keyword options of the law. What changes per run (gains, disturbance, drive
    numbers) is an argument of `run`.

    The integrator's differential states are the formulation's (form.nx) followed by the law's own
    states xc (n_state, e.g. the super-twisting integral; none for a static law): nx = form.nx + n_state,
    xc at x[i_xc] (`states`, blocks "plant" and "xc"). The quadratures, the tracker and the outputs read the
    plant part only. The law, reference, robots and parameter layout are the `graph`'s (a LoopGraph), which
    the sampled loop builds on too.
    """

    controller: str | type[Controller]
    settings: LoopSettings = field(default_factory=LoopSettings)
    params: DeltaParams = field(default_factory=DeltaParams)
    nominal: DeltaParams | None = None
    controller_options: dict = field(default_factory=dict)

    @property
    def formulation(self) -> str:
        return self.settings.formulation

    @property
    def trajectory(self) -> str:
        return self.settings.trajectory

    @property
    def options(self) -> IntegratorOptions:
        return self.graph.options

    # what the graph holds, read where the loop is at hand
    @property
    def controller_cls(self) -> type[Controller]:
        return self.graph.controller_cls

    @property
    def gains_cls(self) -> type[Gains]:
        return self.graph.gains_cls

    @property
    def plant(self) -> DeltaRobot:
        return self.graph.plant

    @property
    def nominal_robot(self) -> DeltaRobot:
        return self.graph.nominal_robot

    @property
    def reference(self) -> Reference:
        return self.graph.reference

    @property
    def law(self) -> Controller:
        return self.graph.law

    @property
    def layout(self) -> ParamLayout:
        return self.graph.layout

    def __post_init__(self) -> None:
        t_build = time.perf_counter()
        if not isinstance(self.settings, LoopSettings):
            raise TypeError(f"settings: expected LoopSettings, got {type(self.settings).__name__}")
        self.settings = self.settings.resolved("reduced")
        g = self.graph = LoopGraph(self.controller, self.settings, self.params, self.nominal, self.controller_options)
        self.controller = g.name  # a Controller subclass is accepted where a name is; the loop reads its name
        self.form = make_formulation(self.formulation, g.plant)

        # differential states: the formulation's, then the controller's own (none for a static law)
        self.states: VectorLayout = g.state_layout(self.form.nx)
        self.nx = self.states.size
        self.i_xc = self.states.slice("xc")
        t = ca.SX.sym("t")
        x = ca.SX.sym("x", self.nx)
        z = ca.SX.sym("z", self.form.nz)
        parts = self.states.split(x)
        x_plant = parts["plant"]
        p = g.p

        theta, dtheta = self.form.joints(x_plant)
        tau_cmd, xc_dot = g.command(t, theta, dtheta, parts["xc"])
        tau, d, ode, alg = g.plant_dynamics(self.form, t, x_plant, z, dtheta, tau_cmd)
        ode = ca.vertcat(ode, xc_dot)
        th_d, quad = g.costs(t, theta, tau, tau_cmd)
        self._dae = {"t": t, "x": x, "z": z, "p": p, "ode": ode, "alg": alg, "quad": quad}
        p_ref = g.reference.cartesian(t)[0]
        self.outputs = ca.Function(
            "outputs", [t, x, z, p],
            [theta, dtheta, th_d, tau, tau_cmd, self.form.platform(x_plant, z), p_ref, d],
            ["t", "x", "z", "p"],
            ["theta", "dtheta", "theta_ref", "tau", "tau_cmd", "platform", "platform_ref", "d"],
        )
        self._integrators: dict[tuple, ca.Function] = {}
        self._sampled: dict[float, SampledLoop] = {}  # per duration
        self._outputs_fast: ca.Function | None = None  # compiled on the first dense run
        self._outputs_maps: dict[int, ca.Function] = {}
        self._trackers: dict[tuple, ca.Function] = {}  # convergence and late RMS on tracked grids
        self.build_time = time.perf_counter() - t_build  # s, graph only; integrators are built on first use

    # ------------------------------------------------------------------ building
    def integrator(self, duration: float, dt: float | None = None) -> ca.Function:
        """The integrator (IDAS; CVODES for the ode formulation) for [0, duration], with output
        every dt (or only at the end)."""
        key = (float(duration), None if dt is None else float(dt))
        F = self._integrators.get(key)
        if F is None:
            if dt is None:
                grid = [float(duration)]
            else:
                n = int(round(duration / dt))
                grid = list(np.linspace(0.0, duration, n + 1)[1:])
            F = make_integrator(f"cl_{self.controller.replace('-', '_')}", self._dae, grid, self.options)
            self._integrators[key] = F
        return F

    def parameters(self, gains: Gains, scenario: Scenario, tau_limit=None) -> np.ndarray:
        """The parameter vector (see `layout`) for one run: gains, disturbance, tuning torque limit, drive
        (`LoopGraph.parameters`)."""
        return self.graph.parameters(gains, scenario, tau_limit)

    def start_pose(self, start: str, offset=None) -> tuple[np.ndarray, np.ndarray]:
        """theta0, theta'0 (rad, rad/s): home at rest, or on the reference at t = 0; plus offset (3,) rad."""
        return self.graph.start_pose(start, offset)

    def initial_state(self, start: str, p: np.ndarray, offset=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x0 (the plant's, then the controller states xc(0)), z0 (consistent) and the command at t = 0,
        tau_cmd(0) (3,) N m."""
        theta0, dtheta0 = self.start_pose(start, offset)
        xc0 = self.law.initial_xc()
        probe = np.zeros(self.form.nx)
        probe[self.form.i_theta], probe[self.form.i_dtheta] = theta0, dtheta0
        x_probe = self.states.pack({"plant": probe, "xc": xc0})
        outs = self.outputs(0.0, x_probe, np.zeros(self.form.nz), p)
        phys = self.layout.unpack(p)["phys"]
        x0, z0 = self.form.initial(theta0, dtheta0, np.asarray(outs[3]).ravel(), np.asarray(outs[7]).ravel(), phys)
        # the law sees theta, theta' (and its own xc) only: the same command as at (x0, z0)
        return self.states.pack({"plant": x0, "xc": xc0}), z0, np.asarray(outs[4]).ravel()

    def meta(self, scenario: Scenario, start: str, duration: float) -> dict:
        return self.graph.meta(scenario, start, duration)

    def sampled(self, duration: float) -> SampledLoop:
        """The sampled-data loop at the settings' rate over `duration` s (built once, then cached)."""
        key = float(duration)
        if key not in self._sampled:
            self._sampled[key] = SampledLoop(self.graph, float(self.settings.sample_rate), key)
        return self._sampled[key]

    def check_scenario(self, scenario: Scenario) -> None:
        """The scenario's settings must be this loop's: sampling and soft start exactly, anything else
        the scenario sets (trajectory, formulation, options) equal."""
        mine, its, default = self.settings, scenario.settings, LoopSettings()
        for f in dataclasses.fields(LoopSettings):
            a, b = getattr(mine, f.name), getattr(its, f.name)
            exact = f.name in ("sample_rate", "soft_start")
            if a != b and (exact or b != getattr(default, f.name)):
                raise InputError(f"{f.name}: scenario {scenario.number} needs {b!r}, this loop was built with {a!r}; "
                                 "build ClosedLoop(controller, <the scenario's settings>)")

    def _tracker(self, n: int, duration: float) -> ca.Function:
        """(theta(0) (3,), the integrator's xf on the rest of linspace(0, duration, n), band) -> convergence
        time (3,) s (NaN: never), RMS of e1 over t >= 1 s (3,) rad: `results.tracking` as a CasADi Function,
        so that the grid stays a DM (converting it to numpy costs more than the run's extra output)."""
        key = (n, float(duration))
        if key not in self._trackers:
            t = np.linspace(0.0, duration, n)
            ref = np.asarray(self.reference.joint.map(n)(t)[0])  # it does not depend on the gains
            th0, xf, band = ca.SX.sym("theta0", 3), ca.SX.sym("xf", self.nx, n - 1), ca.SX.sym("band")
            e = ca.horzcat(th0, xf[self.form.i_theta, :]) - ref
            t_next = ca.DM(np.r_[t[1:], BIG]).T  # a sample outside the band: converged at the next one at best
            late = ca.DM((t >= SETTLE_AFTER - 1e-12).astype(float)).T
            conv, rms = [], []
            for j in range(3):
                last = ca.mmax(ca.if_else(ca.logic_not(ca.fabs(e[j, :]) < band), t_next, -1.0))
                conv.append(ca.if_else(last < 0, 0.0, ca.if_else(last >= 0.5 * BIG, np.nan, last)))
                rms.append(ca.sqrt(ca.sum2(late * e[j, :] ** 2) / max(float(ca.sum2(late)), 1.0)))
            self._trackers[key] = ca.Function("tracking", [th0, xf, band], [ca.vertcat(*conv), ca.vertcat(*rms)])
        return self._trackers[key]

    # ------------------------------------------------------------------ running
    def simulate(self, gains: Gains | None = None, scenario: Scenario | int = 1, start: str = "home",
                 duration: float = 10.0, dt: float = 1e-3, tau_limit=None, offset=None) -> SimResult:
        """One run with dense output on 0:dt:duration (s).

        Parameters
        ----------
        gains : Gains, optional
            The controller's gains (its defaults when None).
        scenario : Scenario or int
            The run's disturbance and drive; its loop settings must be this loop's.
        start : {'home', 'reference'}
        duration, dt : float
            s, the horizon and the output step.
        tau_limit : array_like, optional
            N m per joint, feeds the torque-excess quadrature.
        offset : array_like, optional
            rad, added to the start pose.

        Returns
        -------
        SimResult

        Raises
        ------
        SimulationError
            The integrator failed, or a sampled run diverged.
        """
        if dt is None:
            raise InputError("dt: a simulation needs an output step in s (ClosedLoop.cost runs without one)")
        return self.run(gains, scenario, start, duration, dt=dt, tau_limit=tau_limit, offset=offset)

    def cost(self, gains: Gains | None = None, scenario: Scenario | int = 1, start: str = "home",
             duration: float = 10.0, tau_limit=None, offset=None, track: bool = False,
             band: float = CONVERGENCE_BAND) -> CostResult:
        """One run without dense output: the quadratures (ISE, IAE, ITAE, effort, torque excess) and the command at
        t = 0; with track, also the convergence time within `band` rad and the RMS after 1 s from the 1 ms grid.
        Parameters as `simulate`; returns a CostResult."""
        return self.run(gains, scenario, start, duration, dt=None, tau_limit=tau_limit, offset=offset, track=track,
                        band=band)

    def run(
        self,
        gains: Gains | None = None,
        scenario: Scenario | int = 1,
        start: str = "home",
        duration: float = 10.0,
        dt: float | None = None,
        tau_limit=None,
        offset=None,
        track: bool = False,
        band: float = CONVERGENCE_BAND,
    ) -> SimResult | CostResult:
        """One closed-loop run. dt=None: costs only (CostResult); else dense output on 0:dt:duration.
        tau_limit (N m) feeds the excess quadrature; offset (3,) rad is added to the start pose.
        track (with dt=None): also the convergence time (within `band` rad) and the RMS after 1 s, read
        from the joint states on the integrator's own 1 ms output grid, with no dense output.

        A Ctrl-C (KeyboardInterrupt) during the run is raised when it ends, never taken for a failed
        integration (model/interrupt.py)."""
        return interruptible(self._run, gains, scenario, start, duration, dt, tau_limit, offset, track, band)

    def _run(self, gains, scenario, start, duration, dt, tau_limit, offset, track, band) -> SimResult | CostResult:
        gains = gains if gains is not None else self.gains_cls()
        if not isinstance(scenario, Scenario):
            scenario = get_scenario(scenario)
        self.check_scenario(scenario)
        if self.settings.sampled:
            return self.sampled(duration).run(gains, scenario, start, dt, tau_limit, offset, track, band)
        check_horizon(duration, dt)
        p = self.parameters(gains, scenario, tau_limit)
        x0, z0, tau0 = self.initial_state(start, p, offset)
        tracked = track and dt is None
        F = self.integrator(duration, TRACK_DT if tracked else dt)
        said = io.StringIO()
        try:
            with contextlib.redirect_stderr(said) if self.options.warnings else contextlib.nullcontext():
                out = F(x0=x0, z0=z0, p=p)  # SUNDIALS' messages reach Python's sys.stderr
        except RuntimeError as exc:
            msg = str(exc).strip().splitlines()[-1]
            warned = solver_warnings(said.getvalue())
            raise SimulationError(
                f"{self.controller} in scenario {scenario.number} from {start}: integrator failed ({msg})"
                + (f"; the solver said: {warned[0]}" if warned else "")
            ) from None
        warned = solver_warnings(said.getvalue())
        stats = F.stats()
        if not stats.get("success", True):  # CVODES can return with a failure flag instead of raising
            raise SimulationError(
                f"{self.controller} in scenario {scenario.number} from {start}: integrator failed "
                f"({stats.get('return_status', 'unknown status')})"
            )
        q_end = np.asarray(out["qf"][:, -1]).ravel()  # slice in CasADi: converting a DM to numpy is slow
        meta = self.meta(scenario, start, duration)
        quads = {name: q_end[3 * i : 3 * i + 3] for i, name in enumerate(QUAD_NAMES)}
        quads.update(success=True, message=str(stats.get("return_status", "success")),
                     nsteps=int(stats.get("nsteps", -1)), nfev=int(stats.get("nfevals", -1)), warnings=warned)
        if tracked:
            xf = out["xf"]
            conv, rms = (np.asarray(v).ravel() for v in self._tracker(xf.shape[1] + 1, duration)(
                x0[self.form.i_theta], xf, band))
            return CostResult(meta=meta, tau0=tau0, **quads, convergence=conv, rms_late=rms)
        if dt is None:
            return CostResult(meta=meta, tau0=tau0, **quads)
        X = np.hstack([x0[:, None], np.asarray(out["xf"])])
        Z = np.hstack([z0[:, None], np.asarray(out["zf"])])
        n = X.shape[1]
        tgrid = np.linspace(0.0, duration, n)
        omap = self._outputs_maps.get(n)
        if omap is None:
            if self._outputs_fast is None:
                self._outputs_fast = compiled(self.outputs, self.options)
            omap = self._outputs_maps[n] = self._outputs_fast.map(n)
        o = omap(tgrid, X, Z, p)  # p broadcasts over the grid
        arr = [np.asarray(v).T for v in o]
        return SimResult(
            meta=meta, tau0=tau0, **quads,
            t=tgrid, theta=arr[0], dtheta=arr[1], theta_ref=arr[2], tau=arr[3], tau_cmd=arr[4],
            p=arr[5], p_ref=arr[6], d=arr[7],
        )


SHARED_LOOPS = 16  # loops kept per thread by shared_loop, the least recently used dropped first
_shared = threading.local()


def shared_loop(controller: str | type[Controller], settings: LoopSettings | None = None,
                params: DeltaParams | None = None, nominal: DeltaParams | None = None) -> ClosedLoop:
    """The ClosedLoop for these arguments, built once per thread and kept.

    A second tuning job, objective or replay with the same settings in this process reuses the graph and its
    integrators instead of building them again. The cache is per thread, since a CasADi integrator must not be
    called from two threads at once; it holds at most `SHARED_LOOPS` loops per thread.

    Parameters
    ----------
    controller : str or Controller subclass
        A name of `controllers.CONTROLLERS`, or a Controller subclass (registered or not), kept under the class.
    settings : LoopSettings, optional
        What shapes the graph; the defaults when None.
    params, nominal : DeltaParams, optional
        The plant's parameters (the paper's when None) and the controller's model (the plant's when None).

    Returns
    -------
    ClosedLoop
    """
    settings = (settings or LoopSettings()).resolved("reduced")
    params = params or DeltaParams()
    key = (controller, settings, params, None if nominal == params else nominal)
    cache = getattr(_shared, "loops", None)
    if cache is None:
        cache = _shared.loops = OrderedDict()
    loop = cache.get(key)
    if loop is None:
        loop = cache[key] = ClosedLoop(controller, settings, params=params, nominal=nominal)
        while len(cache) > SHARED_LOOPS:
            cache.popitem(last=False)
    else:
        cache.move_to_end(key)
    return loop


def thread_loops() -> OrderedDict:
    """This thread's `shared_loop` cache (made empty if it has none), for a thread that works for this one while
    it waits (`using_loops`)."""
    cache = getattr(_shared, "loops", None)
    if cache is None:
        cache = _shared.loops = OrderedDict()
    return cache


@contextlib.contextmanager
def using_loops(cache: OrderedDict):
    """This thread uses `cache` (another thread's `thread_loops()`, whose thread waits meanwhile: a loop is never
    used by two threads at once) as its `shared_loop` cache within the block."""
    before = getattr(_shared, "loops", None)
    _shared.loops = cache
    try:
        yield
    finally:
        _shared.loops = before


def simulate(controller: str | type[Controller], gains: Gains | None = None, scenario: Scenario | int = 1, *,
             duration: float = 10.0, dt: float = 1e-3, start: str = "home", params: DeltaParams | None = None,
             nominal: DeltaParams | None = None, settings: LoopSettings | None = None, offset=None) -> SimResult:
    """One closed-loop run with dense output, on a loop built once per thread for its settings (`shared_loop`):
    a second call with the same settings does not rebuild.

    Parameters
    ----------
    controller : str or Controller subclass
        A name of `controllers.CONTROLLERS`, or a Controller subclass (registered or not).
    gains : Gains, optional
        Its gains (the defaults when None).
    scenario : int or Scenario
        1-4 (model/scenarios.py) or a Scenario; its loop settings are used unless `settings` is given.
    duration, dt : float
        s, the horizon and the output step.
    start : {'home', 'reference'}
        At rest at home, or on the reference at t = 0.
    params, nominal : DeltaParams, optional
        The plant (the paper's when None) and the controller's model (the plant's when None).
    settings : LoopSettings, optional
        What shapes the graph (formulation, trajectory, sampling, options); default the scenario's.
    offset : array_like, optional
        rad, added to the start pose.

    Returns
    -------
    SimResult
        Named arrays (t, theta, dtheta, theta_ref, tau, tau_cmd, p, p_ref, d), the quadratures, solver status,
        `metrics()` and `to_pandas()`.

    Examples
    --------
    >>> from controllers import simulate
    >>> run = simulate("bsmc", scenario=2, duration=2.0)
    >>> run.to_pandas().shape[0]
    2001
    """
    sc = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
    loop = shared_loop(controller, settings if settings is not None else sc.settings, params, nominal)
    return loop.simulate(gains, sc, start, duration, dt, offset=offset)
