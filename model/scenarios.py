"""The numbered scenarios shared by every command (docs/conventions.md).

1 and 2 are the paper's; 3 and 4 put the controller on a real drive. A scenario
is a named pair: the loop settings it needs (`LoopSettings`: sampling, soft start;
what shapes the graph) and the numbers of its runs (the disturbance and `Drive`:
saturation, friction, payload, sensing; what changes per run).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from .dae import FORMULATIONS, IntegratorOptions
from .disturbances import DisturbanceSpec
from .errors import InputError
from .trajectories import DEFAULT_TRAJECTORY, check_trajectory

VELOCITY_SOURCES = ("plant", "difference")


@dataclass(frozen=True)
class LoopSettings:
    """What shapes the closed-loop graph.

    Changing a field builds another loop; everything that can change from run to run is a number in
    `Drive` or the disturbance instead (the split of do-mpc's settings against its run-time parameters).

    Parameters
    ----------
    formulation : {"reduced", "lagrange", "ode"} or None, optional
        The plant model of a continuous loop; None: the command's default. A sampled loop always runs
        the ode plant with fixed RK4 substeps of at most `RK4_MAX_STEP` (label `ode+rk4`): only None or
        ode are accepted there.
    trajectory : str, optional
        The reference path (model/trajectories.py).
    sample_rate : float or None, optional
        Hz, sampled-data control (measure, control, zero-order hold; the law at this rate); None:
        continuous control.
    soft_start : float or None, optional
        s, a quintic approach from home at rest to the path's start before the path; None: none.
    options : IntegratorOptions or None, optional
        Integrator tolerances and JIT; None: the closed loop's defaults.

    Raises
    ------
    InputError
        If the formulation or trajectory is unknown, sample_rate or soft_start is not a positive
        number, or a sampled loop asks for another formulation than ode.
    """

    formulation: str | None = None
    trajectory: str = DEFAULT_TRAJECTORY
    sample_rate: float | None = None  # Hz
    soft_start: float | None = None  # s
    options: IntegratorOptions | None = None

    def __post_init__(self) -> None:
        if self.formulation is not None and self.formulation not in FORMULATIONS:
            raise InputError(f"formulation: expected one of {', '.join(FORMULATIONS)}, got {self.formulation!r}")
        check_trajectory(self.trajectory)
        for name in ("sample_rate", "soft_start"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                                  or v <= 0):
                raise InputError(f"{name}: expected a positive number, got {v!r}")
        if self.sampled and self.formulation not in (None, "ode"):
            raise InputError(f"formulation: a sampled-data loop runs the ode plant with fixed RK4 substeps; "
                             f"{self.formulation!r} cannot be honoured (leave it out, or use ode)")

    @property
    def sampled(self) -> bool:
        """True for sampled-data control (a sample rate is set)."""
        return self.sample_rate is not None

    def resolved(self, default_formulation: str = "reduced") -> LoopSettings:
        """These settings with the formulation filled in.

        Parameters
        ----------
        default_formulation : str, optional
            The formulation of a continuous loop that sets none (a sampled loop gets ode).

        Returns
        -------
        LoopSettings
        """
        if self.formulation is not None:
            return self
        return dataclasses.replace(self, formulation="ode" if self.sampled else default_formulation)

    @property
    def label(self) -> str:
        """What actually runs: the formulation, or `ode+rk4` with the substep for a sampled loop."""
        if not self.sampled:
            return self.formulation or "reduced"
        h = 1.0 / self.sample_rate / max(1, math.ceil(1.0 / self.sample_rate / RK4_MAX_STEP - 1e-9))
        return f"ode+rk4 (h = {1e3 * h:.4g} ms)"

    def replace(self, **kw) -> LoopSettings:
        """A copy with some fields changed (validated as the constructor does).

        Parameters
        ----------
        **kw
            Field name -> new value.

        Returns
        -------
        LoopSettings

        Raises
        ------
        InputError
            If the new settings are refused.
        """
        return dataclasses.replace(self, **kw)


RK4_MAX_STEP = 1e-3  # s, the largest RK4 substep of a sampled loop


@dataclass(frozen=True)
class Drive:
    """What separates a real drive from the paper's ideal one, as numbers of a run (no graph change).

    Saturation, friction and the velocity limit act on the plant; delay and sensing act on
    the controller and need a sampled loop (LoopSettings.sample_rate).

    Parameters
    ----------
    tau_max : float or None, optional
        Per-joint torque limit applied to tau_cmd, N m; None: none.
    delay : bool, optional
        One-sample computation delay (sampled loop).
    noise_sigma : float, optional
        Standard deviation of Gaussian noise on the measured theta, rad (sampled loop).
    noise_seed : int, optional
        Seed of that noise.
    encoder_counts : int or None, optional
        Encoder counts per revolution, >= 2; None: no quantisation (sampled loop).
    velocity : {"plant", "difference"}, optional
        The theta' the law sees: the plant's, or the filtered difference of the measurements (sampled loop).
    velocity_filter_hz : float, optional
        Cut-off of the first-order low-pass on the difference, Hz.
    m_load : float, optional
        Plant payload the controller's model does not know, kg.
    mismatch_m1, mismatch_m_b, mismatch_I_ly : float, optional
        Plant m1, m_b and I_ly over the nominal ones.
    viscous : float or None, optional
        Joint viscous friction, N m s/rad; None: the plant's (`DeltaParams.viscous`, zero for the paper's robot).
    coulomb : float or None, optional
        Joint Coulomb friction, N m, smoothed as coulomb tanh(theta' / coulomb_eps); None: the plant's.
    coulomb_eps : float, optional
        rad/s.
    v_max : float or None, optional
        rad/s; the drive fades out torque that pushes |theta'| past it (it cannot brake). None: none.

    Raises
    ------
    InputError
        If a number is negative, not finite, zero where it must be positive, encoder_counts is not an
        integer >= 2, or velocity is unknown.
    """

    tau_max: float | None = None  # N m, per-joint torque limit applied to tau_cmd; None: none
    delay: bool = False  # one-sample computation delay (sampled loop)
    noise_sigma: float = 0.0  # rad, Gaussian noise on measured theta (sampled loop)
    noise_seed: int = 0
    encoder_counts: int | None = None  # counts per revolution; None: no quantisation (sampled loop)
    velocity: str = "plant"  # theta' the law sees: the plant's, or the filtered difference (sampled loop)
    velocity_filter_hz: float = 100.0  # Hz, first-order low-pass on the difference
    m_load: float = 0.0  # kg, plant payload the controller's model does not know
    mismatch_m1: float = 1.0  # plant m1 / nominal m1
    mismatch_m_b: float = 1.0  # plant m_b / nominal m_b
    mismatch_I_ly: float = 1.0  # plant I_ly / nominal I_ly
    viscous: float | None = None  # N m s/rad, joint viscous friction; None: the plant's (DeltaParams.viscous)
    coulomb: float | None = None  # N m, joint Coulomb friction, smoothed as coulomb * tanh(theta' / coulomb_eps)
    coulomb_eps: float = 0.01  # rad/s
    v_max: float | None = None  # rad/s, the drive fades out torque that pushes |theta'| past it (it cannot brake)

    def __post_init__(self) -> None:
        def pos(name, allow_none=True, allow_zero=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 \
                    or (v == 0 and not allow_zero):
                raise InputError(f"{name}: expected a {'non-negative' if allow_zero else 'positive'} number, "
                                 f"got {v!r}")

        for n in ("tau_max", "v_max"):
            pos(n)
        for n in ("noise_sigma", "m_load"):
            pos(n, allow_none=False, allow_zero=True)
        for n in ("viscous", "coulomb"):
            pos(n, allow_zero=True)
        for n in ("velocity_filter_hz", "coulomb_eps", "mismatch_m1", "mismatch_m_b", "mismatch_I_ly"):
            pos(n, allow_none=False)
        if self.encoder_counts is not None and (not isinstance(self.encoder_counts, int) or self.encoder_counts < 2):
            raise InputError(f"encoder_counts: expected an integer >= 2, got {self.encoder_counts!r}")
        if self.velocity not in VELOCITY_SOURCES:
            raise InputError(f"velocity: expected one of {', '.join(VELOCITY_SOURCES)}, got {self.velocity!r}")

    @property
    def sensing(self) -> bool:
        """True if the drive has delay, noise, quantisation or a difference velocity (sampled loop only)."""
        return bool(self.delay or self.noise_sigma or self.encoder_counts or self.velocity != "plant")

    def replace(self, **kw) -> Drive:
        """A copy with some fields changed (validated as the constructor does).

        Parameters
        ----------
        **kw
            Field name -> new value.

        Returns
        -------
        Drive

        Raises
        ------
        InputError
            If a new value is refused.
        """
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class Scenario:
    """A numbered scenario: the loop settings it needs and the numbers of its runs.

    Parameters
    ----------
    number : int
        Its number in `SCENARIOS`.
    name : str
        Short name.
    disturbance : DisturbanceSpec
        The joint-torque disturbance.
    description : str
        One line for the printed tables.
    drive : Drive, optional
        Saturation, friction, payload, sensing.
    settings : LoopSettings, optional
        Sampling, soft start, formulation.

    Raises
    ------
    InputError
        If the drive has sensing (delay, noise, quantisation, a difference velocity) without sampled control.
    """

    number: int
    name: str
    disturbance: DisturbanceSpec
    description: str
    drive: Drive = field(default_factory=Drive)
    settings: LoopSettings = field(default_factory=LoopSettings)

    def __post_init__(self) -> None:
        if self.drive.sensing and not self.settings.sampled:
            raise InputError("sample_rate: delay, noise, quantisation and a difference velocity need sampled-data "
                             "control (set sample_rate)")

    def __str__(self) -> str:
        def fields(obj, skip=()):
            default = type(obj)()
            return ", ".join(f"{f.name}={getattr(obj, f.name)!r}" for f in dataclasses.fields(obj)
                             if f.name not in skip and getattr(obj, f.name) != getattr(default, f.name)) or "defaults"
        return (f"scenario {self.number} ({self.name}): settings [{fields(self.settings)}]; "
                f"run [disturbance {self.disturbance.kind}, drive {fields(self.drive)}]")


DRIVE_LIMITS = Drive(tau_max=30.0, delay=True)
KHZ = LoopSettings(sample_rate=1000.0)
SCENARIOS: dict[int, Scenario] = {
    1: Scenario(1, "nominal", DisturbanceSpec("none"), "exact model, no disturbance"),
    2: Scenario(2, "disturbed", DisturbanceSpec("paper"), "unknown joint-torque disturbance (docs/conventions.md)"),
    3: Scenario(3, "drive limits", DisturbanceSpec("paper"),
                "scenario 2 with 30 N m saturation and 1 kHz sampled control with a one-sample delay",
                DRIVE_LIMITS, KHZ),
    4: Scenario(4, "robust", DisturbanceSpec("paper"),
                "scenario 3 with an unknown 0.3 kg payload, a 2^17-count encoder and 1e-4 rad theta noise",
                DRIVE_LIMITS.replace(m_load=0.3, encoder_counts=2**17, noise_sigma=1e-4, velocity="difference"), KHZ),
}


SETTINGS_FIELDS = tuple(f.name for f in dataclasses.fields(LoopSettings))
DRIVE_FIELDS = tuple(f.name for f in dataclasses.fields(Drive))


def get_scenario(number: int, disturbance: str | None = None, seed: int = 0, scale: float = 1.0,
                 **changes) -> Scenario:
    """A numbered scenario, with its disturbance, settings or drive changed.

    Parameters
    ----------
    number : int
        A key of `SCENARIOS`.
    disturbance : {"paper", "random", "none", "scenario"} or None, optional
        Replaces the scenario's own profile kind; None or "scenario": keep it.
    seed : int, optional
        Seed of a random disturbance.
    scale : float, optional
        Factor on the disturbance amplitude.
    **changes
        Fields of its LoopSettings (e.g. soft_start=0.5, sample_rate=250) or of its Drive (e.g. tau_max=10);
        None leaves a field as the scenario has it.

    Returns
    -------
    Scenario

    Raises
    ------
    InputError
        If the scenario does not exist, a change names an unknown field, or a new value is refused.
    """
    try:
        sc = SCENARIOS[int(number)]
    except (KeyError, ValueError, TypeError):
        raise InputError(
            f"scenario: {number!r} does not exist, expected one of {', '.join(map(str, SCENARIOS))}"
        ) from None
    changes = {k: v for k, v in changes.items() if v is not None}
    unknown = sorted(set(changes) - set(SETTINGS_FIELDS) - set(DRIVE_FIELDS))
    if unknown:
        raise InputError(f"scenario: unknown setting {unknown[0]!r}")
    kind = sc.disturbance.kind if disturbance in (None, "scenario") else disturbance
    settings = sc.settings.replace(**{k: v for k, v in changes.items() if k in SETTINGS_FIELDS})
    drive = sc.drive.replace(**{k: v for k, v in changes.items() if k in DRIVE_FIELDS})
    return Scenario(sc.number, sc.name, DisturbanceSpec(kind, scale, seed, sc.disturbance.phase), sc.description,
                    drive, settings)
