"""The numbered scenarios shared by every command (design.md Sec. 6).

1 and 2 are the paper's; 3 and 4 put the controller on a real drive. A scenario
is a disturbance plus drive options (`Drive`), all off by default.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from .disturbances import DisturbanceSpec

VELOCITY_SOURCES = ("plant", "difference")


@dataclass(frozen=True)
class Drive:
    """What separates a real drive from the paper's ideal one. Units in the comments.

    Saturation, friction and the velocity limit act on the plant; sampling, delay
    and sensing act on the controller (sampled-data mode, `sample_rate` set).
    """

    tau_max: float | None = None  # N m, per-joint torque limit applied to tau_cmd; None: none
    sample_rate: float | None = None  # Hz, zero-order-hold control; None: continuous
    delay: bool = False  # one-sample computation delay (sampled mode)
    noise_sigma: float = 0.0  # rad, Gaussian noise on measured theta (sampled mode)
    noise_seed: int = 0
    encoder_counts: int | None = None  # counts per revolution; None: no quantisation (sampled mode)
    velocity: str = "plant"  # theta' the law sees: the plant's, or the filtered difference (sampled mode)
    velocity_filter_hz: float = 100.0  # Hz, first-order low-pass on the difference
    m_load: float = 0.0  # kg, plant payload the controller's model does not know
    mismatch_m1: float = 1.0  # plant m1 / nominal m1
    mismatch_m_b: float = 1.0  # plant m_b / nominal m_b
    mismatch_I_ly: float = 1.0  # plant I_ly / nominal I_ly
    viscous: float = 0.0  # N m s/rad, joint viscous friction
    coulomb: float = 0.0  # N m, joint Coulomb friction, smoothed as coulomb * tanh(theta' / coulomb_eps)
    coulomb_eps: float = 0.01  # rad/s
    v_max: float | None = None  # rad/s, the drive fades out torque that pushes |theta'| past it (it cannot brake)
    soft_start: float | None = None  # s, quintic approach from home to the path's start first

    def __post_init__(self) -> None:
        def pos(name, allow_none=True, allow_zero=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 \
                    or (v == 0 and not allow_zero):
                raise ValueError(f"{name}: expected a {'non-negative' if allow_zero else 'positive'} number, "
                                 f"got {v!r}")

        for n in ("tau_max", "sample_rate", "v_max", "soft_start"):
            pos(n)
        for n in ("noise_sigma", "m_load", "viscous", "coulomb"):
            pos(n, allow_none=False, allow_zero=True)
        for n in ("velocity_filter_hz", "coulomb_eps", "mismatch_m1", "mismatch_m_b", "mismatch_I_ly"):
            pos(n, allow_none=False)
        if self.encoder_counts is not None and (not isinstance(self.encoder_counts, int) or self.encoder_counts < 2):
            raise ValueError(f"encoder_counts: expected an integer >= 2, got {self.encoder_counts!r}")
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(f"velocity: expected one of {', '.join(VELOCITY_SOURCES)}, got {self.velocity!r}")
        sensing = self.delay or self.noise_sigma or self.encoder_counts or self.velocity != "plant"
        if sensing and self.sample_rate is None:
            raise ValueError("sample_rate: delay, noise, quantisation and a difference velocity need sampled-data "
                             "control (set sample_rate)")

    @property
    def sampled(self) -> bool:
        return self.sample_rate is not None

    def replace(self, **kw) -> Drive:
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class Scenario:
    number: int
    name: str
    disturbance: DisturbanceSpec
    description: str
    drive: Drive = field(default_factory=Drive)


DRIVE_LIMITS = Drive(tau_max=30.0, sample_rate=1000.0, delay=True)
SCENARIOS: dict[int, Scenario] = {
    1: Scenario(1, "nominal", DisturbanceSpec("none"), "exact model, no disturbance"),
    2: Scenario(2, "disturbed", DisturbanceSpec("paper"), "unknown joint-torque disturbance (design.md Sec. 4)"),
    3: Scenario(3, "drive limits", DisturbanceSpec("paper"),
                "scenario 2 with 30 N m saturation and 1 kHz sampled control with a one-sample delay",
                DRIVE_LIMITS),
    4: Scenario(4, "robust", DisturbanceSpec("paper"),
                "scenario 3 with an unknown 0.3 kg payload, a 2^17-count encoder and 1e-4 rad theta noise",
                DRIVE_LIMITS.replace(m_load=0.3, encoder_counts=2**17, noise_sigma=1e-4, velocity="difference")),
}


def get_scenario(number: int, disturbance: str | None = None, seed: int = 0, scale: float = 1.0,
                 **drive_changes) -> Scenario:
    """Scenario `number`; `disturbance` (paper | random | none) replaces its own profile;
    drive_changes override fields of its Drive (e.g. soft_start=0.5)."""
    try:
        sc = SCENARIOS[int(number)]
    except (KeyError, ValueError, TypeError):
        raise ValueError(
            f"scenario: {number!r} does not exist, expected one of {', '.join(map(str, SCENARIOS))}"
        ) from None
    kind = sc.disturbance.kind if disturbance in (None, "scenario") else disturbance
    drive = sc.drive.replace(**{k: v for k, v in drive_changes.items() if v is not None}) if drive_changes else sc.drive
    return Scenario(sc.number, sc.name, DisturbanceSpec(kind, scale, seed, sc.disturbance.phase), sc.description,
                    drive)
