"""Design requirements on the simulated response, per joint and per scenario (docs/requirements.md).

A requirement bounds one metric of one joint in one scenario:

| metric | what | unit |
|---|---|---|
| conv | convergence time: earliest t after which abs(e1) < 2 mrad to the end | s |
| rms | RMS of e1 over t >= 1 s | rad |
| peak | peak abs(tau_cmd), t = 0 included | N m |
| chatter | total variation of tau per second over t >= 1 s | N m/s |
| settle | pick cycle: time from arrival at the place point until within +-0.1 mm to the end of the dwell | s |
| overshoot | pick cycle: largest excursion past the place point during the dwell | mm |
| cart_peak | peak Cartesian tracking error over the cycle (any path: over the run) | mm |

The motion metrics (docs/motion.md) are one value per scenario, the worst cycle's, with no default bound.

The defaults say "no worse than the baseline" (the controller's default gains, same
scenario, same start): conv at most the baseline's + 1 ms (none where the baseline
never converges), rms at most 1.001 x the baseline's + 1e-6 rad, peak at most
1.002 x the baseline's, or the drive's tau_max where the scenario has one. A user
states others as text: `rms<=0.2mrad`, `conv<=0.3`, `s2:conv_1<=0.15s`,
`peak<=30`, `chatter<=500`, or `rms=off` to drop the default. What a user states
replaces the default for the joints and scenarios it names.

The tuner checks each requirement inside the trial's own run, with a margin
(TUNER_MARGIN), so that an independent replay at a tighter tolerance reaches the
same verdict.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from decimal import Decimal, DecimalException, InvalidOperation
from pathlib import Path

import numpy as np

from controllers.results import CONVERGENCE_BAND
from model.errors import InputError, did_you_mean
from model.params import read_yaml

METRICS = {  # name -> (what, SI unit, accepted unit suffixes and their power of ten to SI)
    "conv": ("convergence time", "s", {"": 0, "s": 0, "ms": -3}),
    "rms": ("RMS error after 1 s", "rad", {"": 0, "rad": 0, "mrad": -3, "urad": -6}),
    "peak": ("peak |tau_cmd|", "N m", {"": 0, "nm": 0}),
    "chatter": ("chattering after 1 s", "N m/s", {"": 0, "nm/s": 0}),
    # motion metrics (docs/motion.md): one value per scenario, the worst cycle's; no default bound
    "settle": ("settling time at the place point (+-0.1 mm)", "s", {"": 0, "s": 0, "ms": -3}),
    "overshoot": ("overshoot at the place point", "m", {"": -3, "mm": -3, "um": -6, "m": 0}),
    "cart_peak": ("peak Cartesian tracking error", "m", {"": -3, "mm": -3, "um": -6, "m": 0}),
}
MOTION = ("settle", "overshoot", "cart_peak")  # Cartesian, per scenario (no joint); a bare number is mm
PICK_ONLY = ("settle", "overshoot")  # need a place point: the pick cycle
REQUIREMENT_RULES = "no-worse-than-baseline/1"  # recorded in a study's config: a study from other rules is refused
CONV_SLACK = 1e-3  # s, on the baseline's convergence time
TIME_EPS = 1e-9  # s, rounding of grid times in comparisons
RMS_FACTOR, RMS_FLOOR = 1.001, 1e-6  # on the baseline's RMS, rad (the floor covers integration error)
PEAK_FACTOR = 1.002  # on the baseline's peak command
# The tuner's own check is tighter than the bound by these margins (relative, and absolute where given).
# At the default tolerances a run was within 6.7e-7 rad of a reltol-1e-10 one (measured; a test bounds it at
# 1e-5), so 2e-6 rad on the band covers what a tighter replay can change at a sample; the RMS, a mean over
# 9,000 samples, moves less than the largest error. The baseline itself stays feasible.
TUNER_MARGIN = {"conv_band_abs": 2e-6, "rms": 1e-3, "rms_abs": 5e-7, "peak": 5e-4, "chatter": 1e-3}
TUNER_BAND = CONVERGENCE_BAND - TUNER_MARGIN["conv_band_abs"]  # rad, the tuner's convergence band

_SYNTAX = re.compile(
    r"^\s*(?:s(?P<scenario>\d+):)?(?P<metric>[a-z]+(?:_[a-z]+)*)(?:_(?P<joint>\d+))?\s*"
    r"(?:(?P<op><=)\s*(?P<value>[-+0-9.eE]+|inf)\s*(?P<unit>[a-zA-Z/ ]*)|=\s*(?P<off>off))\s*$"
)
EXAMPLE = ("e.g. 'rms<=0.2mrad', 'conv<=0.3', 's2:conv_1<=0.15s', 'peak<=30', rms=off; on a pick cycle "
           "'settle<=30ms', 'overshoot<=0.05mm', 'cart_peak<=0.5mm' (quoted in a shell)")


class RequirementError(InputError):
    """A requirement that does not parse or validate; exit code 2."""


@dataclass(frozen=True)
class Requirement:
    """metric <= bound (SI units) on `joint` (1-3, None: all) in `scenario` (None: all); bound None: off."""

    metric: str
    bound: float | None
    joint: int | None = None
    scenario: int | None = None

    def __str__(self) -> str:
        head = (f"s{self.scenario}:" if self.scenario is not None else "") + self.metric
        head += f"_{self.joint}" if self.joint is not None else ""
        unit = "m" if METRICS[self.metric][1] == "m" else ""  # a bare length is mm: say the SI unit
        return f"{head}=off" if self.bound is None else f"{head}<={self.bound!r}{unit}"  # repr: reparses exactly

    def applies(self, scenario: int, joint: int | None) -> bool:
        return self.scenario in (None, scenario) and self.joint in (None, joint)


def _number(digits: str | None) -> int | None:
    """A joint's or scenario's number (None: not given; -1: more digits than int() reads, so none that exists)."""
    if not digits:
        return None
    return int(digits) if len(digits) <= 100 else -1


def parse_requirement(text: str, source: str = "requirements") -> Requirement:
    """One requirement from its text (`EXAMPLE`); a RequirementError names `source` (a field, a flag or a file)."""
    m = _SYNTAX.match(str(text))
    if not m:
        raise RequirementError(f"{source}: cannot read {text!r}: expected METRIC<=VALUE[UNIT] with metric one of "
                               f"{', '.join(METRICS)} ({EXAMPLE})")
    metric = m["metric"]
    if metric not in METRICS:
        raise RequirementError(f"{source}: {text!r}: unknown metric {metric!r}, expected one of {', '.join(METRICS)}")
    joint = _number(m["joint"])
    if joint is not None and metric in MOTION:
        raise RequirementError(f"{source}: {text!r}: {metric} is one Cartesian value per scenario, not per joint "
                               f"(write {metric}<=..., without _{m['joint']})")
    if joint is not None and joint not in (1, 2, 3):
        raise RequirementError(f"{source}: {text!r}: joint {m['joint'] if joint == -1 else joint} does not exist, "
                               "expected 1, 2 or 3")
    scenario = _number(m["scenario"])
    if scenario == -1:
        raise RequirementError(f"{source}: {text!r}: scenario {m['scenario']} does not exist")
    if m["off"]:
        return Requirement(metric, None, joint, scenario)
    units = METRICS[metric][2]
    unit = m["unit"].replace(" ", "").lower()
    if unit not in units:
        raise RequirementError(f"{source}: {text!r}: unit {m['unit']!r} is not one for {metric} "
                               f"(expected {', '.join(u for u in units if u) or 'none'})")
    try:  # exact decimal scaling: 5urad is 5e-06, not 5 * 1e-6
        value = float(Decimal(m["value"]).scaleb(units[unit]))
    except (InvalidOperation, ValueError):
        raise RequirementError(f"{source}: {text!r}: {m['value']!r} is not a number") from None
    except DecimalException:  # Overflow: an exponent beyond the decimal context's, 'rms<=1e999999999'
        value = math.inf
    if not (math.isfinite(value) and value > 0):
        raise RequirementError(f"{source}: {text!r}: expected a positive finite bound, got {m['value']}")
    if metric == "rms" and value < RMS_FLOOR:  # below what the integration error lets anyone check
        raise RequirementError(f"{source}: {text!r}: an RMS bound below {RMS_FLOOR:g} rad (1 urad) cannot be checked "
                               "at the default tolerances")
    return Requirement(metric, value, joint, scenario)


def load_requirements(path: str | Path, source: str = "requirements") -> list[Requirement]:
    """A YAML file `require: [rms<=0.2mrad, conv<=0.3, ...]` (the text of one requirement each); errors name
    `source` and the file."""
    doc = read_yaml(Path(path), RequirementError)
    if not isinstance(doc, dict) or set(doc) != {"require"} or not isinstance(doc["require"], list):
        other = next((k for k in doc if k != "require"), None) if isinstance(doc, dict) else None
        hint = f": unknown key {other!r}{did_you_mean(other, ('require',))}" if other is not None else ""
        raise RequirementError(f"{source}: {path}{hint}: expected a mapping with one key 'require' holding a list "
                               f"of requirements ({EXAMPLE})")
    return [parse_requirement(r, f"{source}: {path}") for r in doc["require"]]


def check_scenarios(reqs: list[Requirement], scenarios) -> None:
    for r in reqs:
        if r.scenario is not None and r.scenario not in scenarios:
            raise RequirementError(f"--require: {r} names scenario {r.scenario}, which this run does not have "
                                   f"(scenarios {', '.join(map(str, scenarios))})")


@dataclass(frozen=True)
class BaselineMetrics:
    """What the baseline achieved in one scenario (and draw), per joint: conv s (NaN: never),
    rms rad, peak N m, chatter N m/s; conv_tuner: its convergence time in the tuner's band."""

    conv: tuple[float, float, float]
    rms: tuple[float, float, float]
    peak: tuple[float, float, float]
    chatter: tuple[float, float, float]
    conv_tuner: tuple[float, float, float] | None = None

    @classmethod
    def from_metrics(cls, m, conv_tuner=None) -> BaselineMetrics:
        """From SimResult.metrics() (a DataFrame, one row per joint)."""
        def col(c):
            return tuple(float(v) for v in m[c])
        tuner = None if conv_tuner is None else tuple(float(v) for v in conv_tuner)
        return cls(col("convergence_time"), col("rms_err_after_1s"), col("peak_tau"), col("chattering"), tuner)


def bounds(base: BaselineMetrics, scenario: int, reqs: list[Requirement], tau_max: float | None,
           max_torque: float | None) -> dict[str, np.ndarray]:
    """metric -> (3,) bound in SI units, NaN where there is no requirement. For the tuner (the baseline
    carries conv_tuner), the conv bound is at least the baseline's own convergence time in the tuner's
    tighter band, so that the baseline meets "no worse than the baseline" in the tuner's check too
    (the band margin moves a slow crossing by more than the 1 ms slack; seen at disturbance scale 2)."""
    conv = np.array([c + CONV_SLACK if math.isfinite(c) else np.nan for c in base.conv])
    if base.conv_tuner is not None:
        conv = np.where(np.isfinite(conv) & np.isfinite(base.conv_tuner), np.fmax(conv, base.conv_tuner), conv)
    out = {
        "conv": conv,
        "rms": RMS_FACTOR * np.asarray(base.rms) + RMS_FLOOR,
        "peak": (np.full(3, float(max_torque)) if max_torque is not None
                 else np.full(3, float(tau_max)) if tau_max is not None
                 else PEAK_FACTOR * np.asarray(base.peak)),
        "chatter": np.full(3, np.nan),
        **{m: np.full(1, np.nan) for m in MOTION},
    }
    for r in reqs:  # in order: a later statement wins
        for j in range(len(out[r.metric])):
            if r.applies(scenario, None if r.metric in MOTION else j + 1):
                out[r.metric][j] = np.nan if r.bound is None else r.bound
    return out


def tuner_bound(metric: str, bound: np.ndarray) -> np.ndarray:
    """The tighter bound the tuner checks itself against (conv: the band is tightened instead)."""
    if metric == "conv":
        return bound
    if metric == "rms":  # never below half the bound (the parser refuses bounds under 1 urad)
        return np.maximum(bound * (1.0 - TUNER_MARGIN["rms"]) - TUNER_MARGIN["rms_abs"], 0.5 * bound)
    return bound * (1.0 - TUNER_MARGIN[metric])


def violation(metric: str, value: np.ndarray, bound: np.ndarray, horizon: float,
              scale: np.ndarray | None = None) -> np.ndarray:
    """Violation per joint relative to `scale` (the stated bound; default `bound`), <= 0 when met
    (NaN bound: no requirement, NaN out). A joint that never converges counts as converging after
    the horizon, so it violates any bound."""
    v = np.asarray(value, float)
    if metric == "settle":  # not settled within the dwell: as if it settled a horizon later
        v = np.where(np.isnan(v), horizon + 1.0, v - TIME_EPS)
    if metric == "conv":  # on the time grid: 8.238 + 1e-3 is 8.238999..., which 8.239 must meet
        v = np.where(np.isnan(v), horizon + 1.0, v - TIME_EPS)
    return (v - bound) / (bound if scale is None else scale)


def verdict(metric: str, value: float, base: float, bound: float) -> str:
    """better / worse than the baseline, or violated (beyond the bound); '-' where nothing is compared."""
    never = math.isnan(value) if metric in ("conv", "settle") else False
    eps = TIME_EPS if metric in ("conv", "settle") else 0.0
    if math.isfinite(bound) and (never or value > bound + eps):
        return "violated"
    if metric in ("conv", "settle") and (never or math.isnan(base)):
        return "same" if never and math.isnan(base) else "worse" if never else "better"
    if any(math.isnan(x) for x in (value, base)):
        return "-"
    if math.isclose(value, base, rel_tol=1e-9, abs_tol=0.0):
        return "same"
    return "better" if value < base else "worse"
