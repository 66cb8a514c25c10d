"""What a trial scores: `Problem`, the one place that declares it.

A `Problem` is frozen and validates itself (errors name the field). Everything that
depends on what a trial scores derives from its fields: the `Objective` that scores
trials, the config stored in the study (a resumed study must match it), the study's
default name, the YAML's `tuned` section, and the command-line options of every
command that tunes (`add_problem_options`, `problem_from_args`). A field's metadata
says how it appears on the command line and in the stored config; a subclass that
adds a field reaches all of them with no other edit.

Seeds: `disturbance_seed` (the random disturbance) and `robust_seed` (the robust
draws) belong to the problem, since they change what a trial scores; the sampler's
seed is `tune(seed=)`'s, since it changes only which trials are tried. The CLI's
`--seed S` sets all three, as it always has (a seed not given is 0 for the problem's
two); `--disturbance-seed` and `--robust-seed` set one alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import numbers
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from controllers import CONTROLLERS, Controller
from controllers.closed_loop import START_POSES
from model.dae import FORMULATIONS
from model.disturbances import DISTURBANCE_KINDS
from model.errors import InputError, did_you_mean
from model.motion import PickCycle, TablePath
from model.params import DeltaParams
from model.robot import DeltaRobot
from model.scenarios import SCENARIOS, get_scenario
from model.trajectories import (
    DEFAULT_TRAJECTORY,
    Trajectory,
    check_path,
    resolve_trajectory,
    trajectory_config,
    trajectory_label,
)

from .cli import REQUIREMENTS_GROUP
from .objective import COSTS, Objective
from .requirements import MOTION, PICK_ONLY, REQUIREMENT_RULES, Requirement, check_scenarios, parse_requirement


class ProblemError(InputError):
    """A Problem field with a bad value; `field` names it (the CLI maps it to its flag)."""

    def __init__(self, field_name: str, detail: str) -> None:
        super().__init__(f"{field_name}: {detail}", names=(field_name,))
        self.field, self.detail = field_name, detail


@dataclass(frozen=True)
class Cli:
    """How a Problem field appears on the command line.

    flags: the options that set it (the first is its own); kwargs: argparse's for the first flag, with the
    field's default as the default; add / read: instead of kwargs, a function that registers the options and one
    that reads the field's value from the parsed arguments (None: "not given", the field's default)."""

    flags: tuple[str, ...]
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    add: Callable[[Any, str, Any], None] | None = None
    read: Callable[[argparse.Namespace, str], Any] | None = None
    group: str | None = "problem: what a trial scores"  # None: `add` makes its own group on the parser


_GROUP = "problem: what a trial scores"


def option(*flags: str, config: Callable[[Any, Any], Any] | None = None, config_key: str | None = None,
           add: Callable | None = None, read: Callable | None = None, group: str | None = _GROUP,
           **kwargs: Any) -> dict:
    """Field metadata: the CLI options (flags, argparse kwargs or add/read), and how the field is stored in the
    study's config (config_key, default the field's name; config(problem, value) -> the stored value, default the
    plain value)."""
    cli = Cli(tuple(flags), kwargs, add, read, group)
    return {"cli": cli, "config": config, "config_key": config_key}


def _add_scenarios(g, dest: str, default) -> None:
    from .cli import parse_scenario

    kw = {"required": True} if default is None else {"default": list(default)}
    g.add_argument("--scenario", dest=dest, type=parse_scenario, nargs="+", metavar="N",
                   help="one or more of 1 (nominal), 2 (disturbed), 3 (drive limits), 4 (robust)", **kw)


def _add_requirements(g, dest: str, default) -> None:
    from .cli import add_requirement_options

    add_requirement_options(g, f"{dest}_text", f"{dest}_files", note="; default: no worse than the default gains")


def _read_requirements(a: argparse.Namespace, dest: str) -> tuple[Requirement, ...]:
    from .cli import parse_requirements

    return parse_requirements(getattr(a, f"{dest}_text"), getattr(a, f"{dest}_files"))


def _add_drive(g, dest: str, default) -> None:
    from .cli import add_drive_options

    add_drive_options(g)


def _read_drive(a: argparse.Namespace, dest: str) -> dict:
    from .cli import drive_overrides

    return drive_overrides(a)


def _add_trajectory(g, dest: str, default) -> None:
    from .cli import add_trajectory_options

    add_trajectory_options(g, default, dest)


def _read_trajectory(a: argparse.Namespace, dest: str) -> Trajectory:
    from .cli import read_trajectory

    return read_trajectory(a, dest)


def _add_params(g, dest: str, default) -> None:
    g.add_argument("--params", dest=dest, default=None, metavar="FILE.yaml",
                   help="the plant: a DeltaParams YAML with its joint friction (as studies.identify writes it; the "
                        "controller's model is the same robot); a drive flag (--viscous, --coulomb) given replaces "
                        "the file's friction, --m-load adds a payload the controller does not know (default: the "
                        "paper's robot, no friction)")


def _read_params(a: argparse.Namespace, dest: str) -> DeltaParams | None:
    path = getattr(a, dest)
    if path is None:
        return None
    try:
        return DeltaParams.from_yaml(path)
    except InputError as exc:
        raise InputError(f"--params: {exc}") from None


def _params_config(p, v: DeltaParams | None) -> dict | None:
    return None if v is None or v == DeltaParams() else v.to_dict()


def _add_seed(flag: str, what: str) -> Callable:
    def add(g, dest: str, default) -> None:
        g.add_argument(flag, dest=dest, type=int, default=None, metavar="N",
                       help=f"seed of {what} (default: --seed, else {default})")
    return add


def _read_seed(a: argparse.Namespace, dest: str) -> int | None:
    v = getattr(a, dest)
    return v if v is not None else getattr(a, "seed", None)


@dataclass(frozen=True)
class Problem:
    """What a trial scores. Every field is validated, and a ProblemError names it.

    Parameters
    ----------
    controller : str or Controller subclass
        The law to tune: a name of `controllers.CONTROLLERS`, or a registered Controller class (taken by its name).
    scenarios : tuple of int
        The scenarios each trial runs (1 nominal, 2 disturbed, 3 drive limits, 4 robust).
    cost : {'ise', 'iae', 'itae'}
        The tracking cost on e1, summed over the joints and scenarios.
    effort_weight : float
        Weight on the control effort, normalised by the baseline's (0: none).
    multi_objective : bool
        One objective per scenario (a Pareto front) instead of their sum.
    requirements : tuple of Requirement or str
        Requirements beyond the default "no worse than the default gains" (docs/requirements.md).
    max_torque : float, optional
        N m, a peak |tau_cmd| limit that replaces the peak requirement.
    trajectory : str, TablePath or PickCycle
        The reference path: a name of `model.trajectories.TRAJECTORIES`, 'pick' (the pick-and-place cycle with
        its defaults), a `PickCycle`, the path of a `t,x,y,z` CSV file (read and checked against the workspace
        here; the rows are what the study keeps) or a `TablePath` (docs/motion.md).
    start : str
        The start pose ('home' at rest, or 'reference' on the path at t = 0).
    duration : float
        s, the horizon of every run (more than 1 s: the RMS after 1 s needs a window).
    disturbance : str
        'scenario' keeps the scenario's own joint-torque disturbance, else one of `DISTURBANCE_KINDS`.
    disturbance_scale : float
        Amplitude factor of the disturbance.
    disturbance_seed : int
        Seed of a random disturbance.
    formulation : {'ode', 'reduced', 'lagrange'}
        The plant model (docs/model.md).
    drive : mapping
        Drive fields overriding the scenarios' own (tau_max N m, sample_rate Hz, ...; tuning.cli.DRIVE_OPTIONS).
    robust, robust_cvar, robust_seed : int, float or None, int
        Score each scenario over `robust` random draws (0: off), by their mean or the CVaR at alpha `robust_cvar`;
        the draws' seed.
    params : DeltaParams or None
        The plant, with its joint friction (None: the paper's robot without friction). The controller's nominal
        model is the same robot; the drive's mismatch factors and payload (`drive`) act on top of it, and a
        drive's own friction replaces the plant's. The control laws model no friction.

    Raises
    ------
    ProblemError
        A field with a bad value (an InputError; `.field` names it).

    Examples
    --------
    >>> p = Problem(controller="bsmc", scenarios=(2,))
    >>> p.study_name()
    'bsmc-s2-ise'
    """

    controller: str = field(default="bsmc", metadata=option(  # a name (a registered Controller subclass: its name)
        "--controller", choices=list(CONTROLLERS), help="controller to tune"))
    scenarios: tuple[int, ...] = field(default=(2,), metadata=option("--scenario", add=_add_scenarios))
    cost: str = field(default="ise", metadata=option("--cost", choices=COSTS, help="tracking cost on e1"))
    effort_weight: float = field(default=0.0, metadata=option(  # x effort / baseline effort
        "--effort-weight", type=float, metavar="W", help="weight on control effort, normalised by the baseline's"))
    multi_objective: bool = field(default=False, metadata=option(
        "--multi-objective", action="store_true", help="one objective per scenario (Pareto front)"))
    requirements: tuple[Requirement, ...] = field(default=(), metadata=option(
        "--require", "--requirements", add=_add_requirements, read=_read_requirements, config_key="requirements",
        config=lambda p, v: {"rules": REQUIREMENT_RULES, "stated": [str(r) for r in v]},
        group=REQUIREMENTS_GROUP))
    max_torque: float | None = field(default=None, metadata=option(  # N m
        "--max-torque", type=float, metavar="NM",
        help="peak |tau_cmd| limit in N m, replaces the peak requirement (default: the drive's tau_max where the "
             "scenario has one, else 1.002 x the baseline's peak per joint)"))
    trajectory: Trajectory = field(default=DEFAULT_TRAJECTORY, metadata=option(  # a name, 'pick' or a CSV file
        "--trajectory", "--cycle-time", "--pick", "--dwell", add=_add_trajectory, read=_read_trajectory,
        config=lambda p, v: trajectory_config(v)))
    start: str = field(default="home", metadata=option(
        "--start", choices=START_POSES, help="home: at rest at (0, 0, -0.7) m; reference: on the reference at t = 0"))
    duration: float = field(default=10.0, metadata=option(  # s
        "--duration", type=float, metavar="S", help="horizon of every run in s"))
    disturbance: str = field(default="scenario", metadata=option(
        "--disturbance", choices=("scenario",) + DISTURBANCE_KINDS,
        help="replace the scenario's own joint-torque disturbance (scenario: keep it)"))
    disturbance_scale: float = field(default=1.0, metadata=option(
        "--disturbance-scale", type=float, metavar="FACTOR", help="amplitude factor of the disturbance"))
    disturbance_seed: int = field(default=0, metadata=option(
        "--disturbance-seed", add=_add_seed("--disturbance-seed", "the random disturbance"), read=_read_seed,
        config_key="seed_disturbance", config=lambda p, v: v if p.disturbance == "random" else None))
    formulation: str = field(default="ode", metadata=option(
        "--formulation", choices=sorted(FORMULATIONS),
        help="plant model: ode (reduced, p by closed-form FK, CVODES; fastest), reduced, lagrange"))
    drive: Mapping[str, Any] = field(default_factory=dict, metadata=option(  # Drive fields, overriding the scenario's
        "--tau-max", add=_add_drive, read=_read_drive, config=lambda p, v: dict(sorted(v.items())), group=None))
    robust: int = field(default=0, metadata=option(  # draws
        "--robust", type=int, metavar="K",
        help="score each scenario by the mean over K random draws (payload, disturbance phase, noise seed); every "
             "draw must meet every requirement"))
    robust_cvar: float | None = field(default=None, metadata=option(
        "--robust-cvar", type=float, metavar="ALPHA",
        help="with --robust: the mean of the worst (1 - ALPHA) share of the draws (CVaR) instead"))
    robust_seed: int = field(default=0, metadata=option(
        "--robust-seed", add=_add_seed("--robust-seed", "the robust draws"), read=_read_seed,
        config=lambda p, v: v if p.robust else None))
    params: DeltaParams | None = field(default=None, metadata=option(  # the plant; None: the paper's robot
        "--params", add=_add_params, read=_read_params, config=_params_config))

    def __post_init__(self) -> None:
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731 (frozen: normalise once)
        if isinstance(self.controller, type) and issubclass(self.controller, Controller):
            if CONTROLLERS.get(self.controller.name) is not self.controller:
                # the study stores the law by name: worker processes, a resumed study and the YAML look it up
                raise ProblemError("controller", f"{self.controller.__qualname__} is not registered; a tuned law is "
                                                 "stored by name: declare it with register=True")
            set_("controller", self.controller.name)
        if self.controller not in CONTROLLERS:
            near = did_you_mean(self.controller, CONTROLLERS)
            raise ProblemError("controller", f"unknown {self.controller!r}{near}, expected one of "
                                             f"{', '.join(CONTROLLERS)}")
        one = isinstance(self.scenarios, numbers.Integral) and not isinstance(self.scenarios, bool)
        items = (self.scenarios,) if one else self.scenarios
        if isinstance(items, str | bytes | Mapping) or not isinstance(items, Iterable) \
                or not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) for s in items):
            raise ProblemError("scenarios", f"expected a scenario number or a tuple of them, e.g. (2,) or (2, 3), "
                                            f"got {self.scenarios!r}")
        scen = tuple(dict.fromkeys(int(s) for s in items))
        if not scen:
            raise ProblemError("scenarios", "give at least one scenario")
        for s in scen:
            if s not in SCENARIOS:
                raise ProblemError("scenarios", f"scenario {s} does not exist (expected one of "
                                                f"{', '.join(map(str, sorted(SCENARIOS)))})")
        set_("scenarios", scen)
        if self.cost not in COSTS:
            raise ProblemError("cost", f"expected one of {', '.join(COSTS)}, got {self.cost!r}"
                                       f"{did_you_mean(self.cost, COSTS)}")
        for name, lo, hi in (("effort_weight", 0.0, math.inf), ("disturbance_scale", 0.0, math.inf)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
                raise ProblemError(name, f"expected a finite number >= 0, got {v!r}")
            set_(name, float(v))
        if not (isinstance(self.duration, (int, float)) and math.isfinite(self.duration) and self.duration > 1.0):
            raise ProblemError("duration", f"expected more than 1 s (the RMS after 1 s needs a window), got "
                                           f"{self.duration!r}")
        set_("duration", float(self.duration))
        if self.max_torque is not None:
            if not (isinstance(self.max_torque, (int, float)) and math.isfinite(self.max_torque)
                    and self.max_torque > 0):
                raise ProblemError("max_torque", f"expected a positive torque in N m, got {self.max_torque!r}")
            set_("max_torque", float(self.max_torque))
        try:
            traj = resolve_trajectory(self.trajectory)
            if isinstance(traj, TablePath | PickCycle):
                check_path(traj, DeltaRobot(self.params if isinstance(self.params, DeltaParams) else None),
                           self.duration)
        except InputError as exc:
            detail = str(exc)
            raise ProblemError("trajectory", detail.removeprefix("trajectory: ")) from None
        set_("trajectory", traj)
        if self.start not in START_POSES:
            raise ProblemError("start", f"expected one of {', '.join(START_POSES)}, got {self.start!r}")
        if self.disturbance not in ("scenario",) + DISTURBANCE_KINDS:
            raise ProblemError("disturbance", f"expected one of scenario, {', '.join(DISTURBANCE_KINDS)}, "
                                              f"got {self.disturbance!r}")
        if self.formulation not in FORMULATIONS:
            raise ProblemError("formulation", f"expected one of {', '.join(FORMULATIONS)}, got {self.formulation!r}")
        for name in ("disturbance_seed", "robust_seed", "robust"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ProblemError(name, f"expected a whole number >= 0, got {v!r}")
        if self.robust_cvar is not None and not (0.0 < self.robust_cvar < 1.0 and self.robust):
            raise ProblemError("robust_cvar", f"expected alpha in (0, 1) together with robust draws, got "
                                              f"{self.robust_cvar}")
        if self.multi_objective and len(scen) < 2:
            raise ProblemError("multi_objective", "needs two or more scenarios, one objective each")
        given = self.requirements
        if isinstance(given, str | Requirement):  # one requirement, as a user types it
            given = (given,)
        if isinstance(given, bytes | Mapping) or not isinstance(given, Iterable) \
                or not all(isinstance(r, str | Requirement) for r in given):
            raise ProblemError("requirements", "expected a requirement text (e.g. 'peak<=500'), a Requirement or a "
                                               f"tuple of them, got {given!r}")
        reqs = tuple(r if isinstance(r, Requirement) else parse_requirement(r, "requirements") for r in given)
        try:
            check_scenarios(list(reqs), scen)
        except InputError as exc:
            raise ProblemError("requirements", str(exc)) from None
        if isinstance(traj, PickCycle) and any(r.metric in MOTION and r.bound is not None for r in reqs) \
                and not traj.place_arrivals(self.duration):
            ends = traj.arrival.t0 + traj.arrival.duration + traj.dwell  # s, the first dwell at the place point
            raise ProblemError("duration", f"{self.duration:g} s holds no complete pick cycle (the first dwell at the "
                                           f"place point ends at {ends:.4g} s): a motion requirement would not be "
                                           "checked")
        for r in reqs:
            if r.metric in PICK_ONLY and r.bound is not None and not isinstance(traj, PickCycle):
                raise ProblemError("requirements", f"{r} needs a place point: the pick cycle (trajectory 'pick'), "
                                                   f"not {trajectory_label(traj)}")
        set_("requirements", reqs)
        if self.params is not None and not isinstance(self.params, DeltaParams):
            raise ProblemError("params", f"expected a DeltaParams or None, got {self.params!r}")
        if self.params == DeltaParams():
            set_("params", None)  # the paper's robot, named one way
        if not isinstance(self.drive, Mapping):
            raise ProblemError("drive", f"expected a mapping of Drive fields, got {self.drive!r}")
        set_("drive", _FrozenDict(sorted(self.drive.items())))
        try:
            for s in scen:  # the drive fields, and the formulation against the sampling
                get_scenario(s, **self.drive).settings.replace(formulation=self.formulation,
                                                               trajectory=self.trajectory)
        except InputError as exc:
            raise ProblemError("drive" if self.drive else "formulation", str(exc)) from None

    # ------------------------------------------------------------------ what derives from it
    def objective(self) -> Objective:
        """The Objective that scores this problem's trials (it builds its loops on first use)."""
        return Objective(
            self.controller, self.scenarios, self.cost, self.effort_weight, self.trajectory, self.start,
            self.disturbance, seed=self.disturbance_seed, max_torque=self.max_torque,
            requirements=self.requirements, disturbance_scale=self.disturbance_scale, duration=self.duration,
            formulation=self.formulation, drive=dict(self.drive), robust=self.robust, robust_cvar=self.robust_cvar,
            robust_seed=self.robust_seed, params=self.params,
        )

    def config(self) -> dict[str, Any]:
        """The config stored in the study (user attribute `config`): a resumed study must match it."""
        out = {}
        for f in dataclasses.fields(self):
            meta = f.metadata
            v = getattr(self, f.name)
            key = meta.get("config_key") or f.name
            out[key] = meta["config"](self, v) if meta.get("config") else _plain(v)
        return out

    def study_name(self) -> str:
        """The study's default name: the controller, scenarios and cost, then a short tag per field that is not
        at its default (requirements by a hash of their text; the full text is in the stored config)."""
        name = f"{self.controller}-s{'-'.join(map(str, self.scenarios))}-{self.cost}"
        if self.effort_weight:
            name += f"-w{self.effort_weight:g}"
        if self.max_torque is not None:
            name += f"-max{self.max_torque:g}"
        if self.robust:
            name += f"-robust{self.robust}" + (f"-cvar{self.robust_cvar:g}" if self.robust_cvar is not None else "")
        if self.drive:
            name += "-" + "-".join(f"{k}{v}" for k, v in sorted(self.drive.items()))
        if self.disturbance_scale != 1.0:
            name += f"-dscale{self.disturbance_scale:g}"
        if self.requirements:
            name += "-req" + hashlib.sha1(";".join(map(str, self.requirements)).encode()).hexdigest()[:6]
        if self.trajectory != DEFAULT_TRAJECTORY:
            name += f"-{trajectory_label(self.trajectory)}"  # a table path by a hash of its rows
        if self.start != "home":
            name += f"-{self.start}"
        if self.disturbance != "scenario":
            name += f"-{self.disturbance}" + (f"{self.disturbance_seed}" if self.disturbance == "random" else "")
        if self.duration != 10.0:
            name += f"-T{self.duration:g}"
        if self.params is not None:  # another robot: by a hash of its parameters (the full set is in the config)
            name += "-robot" + hashlib.sha1(repr(sorted(self.params.to_dict().items())).encode()).hexdigest()[:6]
        for f in dataclasses.fields(self):  # fields a subclass adds: tagged when not at their default
            if f.name not in _NAMED and getattr(self, f.name) != _default(f):
                name += f"-{f.name}{_plain(getattr(self, f.name))}"
        return name + ("-mo" if self.multi_objective else "")

    def tuned(self) -> dict[str, Any]:
        """The problem's part of the YAML's `tuned` section: every field (plain values), and what ran."""
        obj = self.objective()
        out = {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}
        out.pop("requirements")
        out["requirements_stated"] = [str(r) for r in self.requirements]
        out["scenarios"] = list(self.scenarios)
        out["disturbance"] = _effective_disturbance(obj)
        out["drive"] = {int(s): {k: v for k, v in dataclasses.asdict(obj.scenario(s).drive).items()
                                 if v not in (None, False)} for s in self.scenarios}
        out["settings"] = {int(s): {k: getattr(obj.loop_settings(obj.scenario(s)), k)
                                    for k in ("sample_rate", "soft_start")} for s in self.scenarios}
        out["ran"] = {int(s): obj.loop_settings(obj.scenario(s)).label for s in self.scenarios}
        out["robust"] = ({"draws": self.robust, "cvar": self.robust_cvar, "seed": self.robust_seed,
                          "common_random_numbers": True} if self.robust else None)
        out.pop("robust_cvar")
        out.pop("robust_seed")
        out.pop("params")  # the YAML's model section holds the plant
        if self.disturbance == "random":
            out["disturbance_seed"] = int(self.disturbance_seed)
        else:
            out.pop("disturbance_seed")
        if added := self.added_fields():  # a subclass's: so that any reader of the YAML takes them
            out["added_fields"] = added
        return out

    @classmethod
    def added_fields(cls) -> list[str]:
        """The fields this subclass adds to Problem (none for Problem itself)."""
        return [f.name for f in dataclasses.fields(cls) if f.name not in _BASE_FIELDS]

    def replace(self, **changes: Any) -> Problem:
        return dataclasses.replace(self, **changes)


_BASE_FIELDS = frozenset(f.name for f in dataclasses.fields(Problem))
_NAMED = {"controller", "scenarios", "cost", "effort_weight", "max_torque", "robust", "robust_cvar", "drive",
          "disturbance_scale", "requirements", "trajectory", "start", "disturbance", "disturbance_seed", "duration",
          "multi_objective", "formulation", "robust_seed",
          "params"}  # Problem.study_name's own tags (or none, by design)


class _FrozenDict(dict):
    """A dict that cannot change (a frozen Problem's drive) and hashes by its items."""

    def _frozen(self, *a, **kw):
        raise TypeError("Problem.drive cannot change; use Problem.replace(drive=...)")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _frozen  # type: ignore[assignment]

    def __hash__(self) -> int:  # type: ignore[override]
        return hash(tuple(sorted(self.items())))


def _plain(v: Any) -> Any:
    if isinstance(v, TablePath | PickCycle):
        return trajectory_config(v)
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if isinstance(v, Requirement):
        return str(v)
    return v


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def _effective_disturbance(obj: Objective) -> str | dict[int, str]:
    kinds = {s: obj.scenario(s).disturbance.kind for s in obj.scenarios}
    return next(iter(kinds.values())) if len(set(kinds.values())) == 1 else kinds


# ---------------------------------------------------------------------- the command line
@dataclass(frozen=True)
class Takes:
    """How a command that tunes takes the Problem's fields.

    fixed: field -> why the command sets it itself (it is then not a flag); defaults: field -> the command's own
    default where it differs from the field's (None for `scenarios`: the flag is required)."""

    fixed: Mapping[str, str] = field(default_factory=dict)
    defaults: Mapping[str, Any] = field(default_factory=dict)


#: The one place that says which Problem fields each command that tunes does not take as a flag, and why.
COMMANDS: dict[str, Takes] = {
    "tuning.search": Takes(defaults={"scenarios": None}),
    "studies.fair": Takes(fixed={
        "controller": "every controller of --controllers is tuned, one search each",
        "scenarios": "its own --scenarios (default 1 2), the scenarios every controller is compared on",
        "max_torque": "its own --max-torque (default 30 N m), one limit for every controller",
        "requirements": "conv and rms off for every controller, plus each --require",
        "disturbance_seed": "each search's seed (--seeds)",
        "robust_seed": "each search's seed (--seeds)",
    }),
    "studies.seeds": Takes(fixed={
        "disturbance_seed": "each run's seed (--seeds), as tuning.search --seed sets it",
        "robust_seed": "each run's seed (--seeds), as tuning.search --seed sets it",
    }, defaults={"scenarios": None}),
    "studies.bench": Takes(),  # the tuning and workers sections run this problem (default bsmc, scenario 2)
}


def add_problem_options(ap: argparse.ArgumentParser, cls: type[Problem] = Problem,
                        fixed: tuple[str, ...] = (), command: str | None = None) -> None:
    """Register the options of every field of `cls` but those in `fixed` or that `command` (a key of COMMANDS)
    sets itself, each group once, with the field's default (or the command's)."""
    takes = COMMANDS[command] if command is not None else Takes()
    skip = set(fixed) | set(takes.fixed)
    groups: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        cli: Cli = f.metadata["cli"]
        if cli.group is None:
            g = ap
        elif (g := groups.get(cli.group)) is None:
            g = groups[cli.group] = ap.add_argument_group(cli.group)
        default = takes.defaults.get(f.name, _default(f))
        if cli.add is not None:
            cli.add(g, f.name, default)
        else:
            kw = dict(cli.kwargs)
            if kw.get("action") != "store_true":
                kw.setdefault("default", default)
            g.add_argument(cli.flags[0], dest=f.name, **kw)


def problem_from_args(a: argparse.Namespace, cls: type[Problem] = Problem, fixed: Mapping[str, Any] | None = None,
                      **extra: Any) -> Problem:
    """The Problem the parsed options describe (fields in `fixed` from there). A bad value raises InputError
    naming the field's flag."""
    kw = dict(fixed or {})
    for f in dataclasses.fields(cls):
        if f.name in kw:
            continue
        cli: Cli = f.metadata["cli"]
        v = cli.read(a, f.name) if cli.read is not None else getattr(a, f.name)
        if v is not None:
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    kw.update(extra)
    try:
        return cls(**kw)
    except ProblemError as exc:
        raise InputError(f"{flag_of(cls, exc.field)}: {exc.detail}") from None


def flag_of(cls: type[Problem], name: str) -> str:
    """The command-line flag of a field (the field's name when it has none)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata["cli"].flags[0]
    return name


def problem_flags(cls: type[Problem] = Problem) -> dict[str, tuple[str, ...]]:
    """field -> the flags that set it."""
    return {f.name: f.metadata["cli"].flags for f in dataclasses.fields(cls)}
