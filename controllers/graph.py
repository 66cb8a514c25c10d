"""What both closed loops build their graphs from: one controller's law, its reference, the plant and the parameters.

`ClosedLoop` (closed_loop.py: the law in continuous time, one IDAS or CVODES integrator) and `SampledLoop`
(sampled.py: the law at a fixed rate, fixed RK4 substeps of the plant between samples) each take one `LoopGraph`:
the parameter vector p and its named blocks (layout.py), the law and its state count, the plant and nominal robots,
the reference, and the terms both right-hand sides are made of (the law's command, the drive, the plant under the
disturbance, the cost integrands). What a run packs into p, where it starts and what its result's meta say are
here too, so neither loop reads the other's attributes and the two cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import numpy as np

from model import DeltaParams, DeltaRobot
from model.dae import Formulation, IntegratorOptions
from model.disturbances import disturbance
from model.errors import InputError
from model.scenarios import LoopSettings, Scenario
from model.trajectories import HOME, make_reference

from .base import Controller, Gains, get_controller
from .drive import BIG, applied, drive_values, friction, sensing_values
from .layout import DRIVE_BLOCKS, SENSING_BLOCKS, ParamLayout, VectorLayout
from .results import quadrature_integrand

START_POSES = ("home", "reference")

# Default closed-loop tolerances: within 1e-5 rad of a reltol-1e-10 run (tested).
DEFAULT_OPTIONS = IntegratorOptions(reltol=1e-6, abstol=1e-8, max_num_steps=200_000)


class LoopGraph:
    """The symbols and terms of one controller's closed loop, shared by the continuous and the sampled loop.

    Parameters
    ----------
    controller : str or Controller subclass
        A name of `controllers.CONTROLLERS`, or a Controller subclass (registered or not), taken as it is.
    settings : LoopSettings
        What shapes the graph, resolved (`LoopSettings.resolved`).
    params : DeltaParams
        The plant's parameters.
    nominal : DeltaParams, optional
        The controller's model (the plant's if None).
    controller_options : mapping, optional
        Keyword options of the law.

    Raises
    ------
    InputError
        An unknown controller name, or a trajectory or soft start the reference refuses.

    Attributes
    ----------
    controller_cls : type[Controller]
        The class the law is built from; `name` is its name, `gains_cls` its gains.
    plant, nominal_robot : DeltaRobot
        The plant and the controller's model (the same object when `nominal` is the plant's).
    reference : Reference
        The joint and Cartesian reference, on the controller's model.
    law : Controller
        The control law; `n_xc` states of its own (0 for a static law).
    layout : ParamLayout
        The parameter vector; `p` is its symbol and `blocks` its named blocks (views of `p`).
    """

    def __init__(self, controller: str | type[Controller], settings: LoopSettings, params: DeltaParams,
                 nominal: DeltaParams | None = None, controller_options: Mapping | None = None) -> None:
        cls = get_controller(controller)
        self.controller_cls = cls
        self.name = cls.name
        self.gains_cls: type[Gains] = cls.gains_cls
        self.settings = settings
        self.plant = DeltaRobot(params)
        self.nominal_robot = self.plant if nominal in (None, params) else DeltaRobot(nominal)
        self.reference = make_reference(settings.trajectory, self.nominal_robot, settings.soft_start)
        self.law = cls(self.nominal_robot, self.reference, **dict(controller_options or {}))
        self.layout = ParamLayout.closed_loop(self.gains_cls.size())
        self.p, self.blocks = self.layout.symbols()

    # ------------------------------------------------------------------ symbols
    @property
    def options(self) -> IntegratorOptions:
        """The settings' integrator (and JIT) options, `DEFAULT_OPTIONS` when they set none."""
        return self.settings.options or DEFAULT_OPTIONS

    @property
    def n_xc(self) -> int:
        """The law's own states."""
        return self.law.n_state

    @property
    def gains(self) -> ca.SX:
        return self.blocks["gains"]

    @property
    def tau_limit(self) -> ca.SX:
        return self.blocks["tau_limit"]

    @property
    def drive(self) -> dict[str, ca.SX]:
        """The blocks of DRIVE_BLOCKS by name (what the drive and the plant read)."""
        return self.layout.pick(self.blocks, DRIVE_BLOCKS)

    @property
    def sensing(self) -> dict[str, ca.SX]:
        """The blocks of SENSING_BLOCKS by name (what only the sampled loop reads)."""
        return self.layout.pick(self.blocks, SENSING_BLOCKS)

    def state_layout(self, plant_nx: int, carried: tuple[tuple[str, int], ...] = ()) -> VectorLayout:
        """A loop's state vector: the plant's states ("plant", plant_nx), what the loop carries besides, then the
        law's own states ("xc", n_xc) last."""
        return VectorLayout((("plant", plant_nx),) + tuple(carried) + (("xc", self.n_xc),))

    # ------------------------------------------------------------------ terms
    def command(self, t, theta, dtheta, xc, law: ca.Function | None = None) -> tuple[ca.SX, ca.SX]:
        """The law's command tau_cmd (3,) and its states' derivative xc' (n_xc,) from what it measures.

        Parameters
        ----------
        t, theta, dtheta, xc : casadi.SX
            Time, the measured joint angles and velocities, the law's own states.
        law : casadi.Function, optional
            A law to call instead of the graph's own (with the signature of `Controller.dynamics`, given the
            gains block as k), e.g. the compiled C of studies.codegen through `casadi.external`.

        Returns
        -------
        tau_cmd, xc_dot : casadi.SX
        """
        return (self.law.dynamics if law is None else law)(t, theta, dtheta, xc, self.gains)

    def applied(self, tau_cmd, dtheta) -> ca.SX:
        """The torque the drive delivers for the command (saturation, velocity limit; drive.applied)."""
        return applied(tau_cmd, dtheta, self.drive)

    def disturbance(self, t) -> ca.SX:
        """d(t) (3,) N m, of the parameters' disturbance block."""
        return disturbance(t, self.blocks["disturbance"])

    def plant_dynamics(self, form: Formulation, t, x, z, dtheta, tau_cmd) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """What the drive applies and the plant does under the held command.

        Parameters
        ----------
        form : Formulation
            The plant's equations (model.dae), built on `plant`.
        t, x, z, dtheta, tau_cmd : casadi.SX
            Time, the formulation's states, its algebraic states, the joint velocities and the command.

        Returns
        -------
        tau, d, ode, alg : casadi.SX
            The applied torque (saturation, velocity limit), the disturbance, the formulation's ode and alg.
        """
        dv = self.drive
        tau = self.applied(tau_cmd, dtheta)
        d = self.disturbance(t)
        ode, alg = form.dae(x, z, tau - friction(dtheta, dv), d, dv["phys"])
        return tau, d, ode, alg

    def costs(self, t, theta, tau, tau_cmd) -> tuple[ca.SX, ca.SX]:
        """The joint reference theta_d(t) and the integrands of results.QUAD_NAMES (one definition for both
        loops)."""
        th_d = self.reference.joint(t)[0]
        return th_d, quadrature_integrand(t, theta - th_d, tau, tau_cmd, self.tau_limit)

    # ------------------------------------------------------------------ numbers of a run
    def parameters(self, gains: Gains, scenario: Scenario, tau_limit=None) -> np.ndarray:
        """The parameter vector (see `layout`) for one run: gains, disturbance, tuning torque limit, drive.

        Parameters
        ----------
        gains : Gains
            An instance of `gains_cls`.
        scenario : Scenario
            Its disturbance and drive.
        tau_limit : array_like, optional
            N m per joint, the excess quadrature's limit (none when None or infinite).

        Returns
        -------
        numpy.ndarray
            (layout.size,).

        Raises
        ------
        TypeError
            The gains are not the controller's.
        """
        if not isinstance(gains, self.gains_cls):
            raise TypeError(f"gains: expected {self.gains_cls.__name__} for {self.name}, got {type(gains).__name__}")
        lim = np.full(3, np.inf) if tau_limit is None else np.broadcast_to(np.asarray(tau_limit, float), (3,))
        lim = np.where(np.isfinite(lim), lim, BIG)
        return self.layout.pack({"gains": gains.vector(), "disturbance": scenario.disturbance.vector(),
                                 "tau_limit": lim, **drive_values(scenario.drive, self.plant),
                                 **sensing_values(scenario.drive, self.settings.sample_rate)})

    def start_pose(self, start: str, offset=None) -> tuple[np.ndarray, np.ndarray]:
        """theta0, theta'0 (rad, rad/s): home at rest, or on the reference at t = 0; plus offset (3,) rad.

        Raises
        ------
        InputError
            `start` is not one of START_POSES.
        """
        if start == "home":
            theta0 = self.plant.inverse_kinematics(HOME)
            dtheta0 = np.zeros(3)
        elif start == "reference":
            th, dth, _ = self.reference.joint(0.0)
            theta0, dtheta0 = np.asarray(th).ravel(), np.asarray(dth).ravel()
        else:
            raise InputError(f"start: unknown {start!r}, expected one of {', '.join(START_POSES)}")
        if offset is not None:
            theta0 = theta0 + np.broadcast_to(np.asarray(offset, float), (3,))
        return theta0, dtheta0

    def meta(self, scenario: Scenario, start: str, duration: float) -> dict:
        """What a run's result records about its loop and scenario."""
        return {
            "controller": self.name, "scenario": scenario.number, "start": start,
            "trajectory": self.settings.trajectory, "formulation": self.settings.label,
            "disturbance": scenario.disturbance.kind, "duration": float(duration),
            "tau_max": scenario.drive.tau_max, "sample_rate": self.settings.sample_rate,
            "soft_start": self.settings.soft_start,
        }
