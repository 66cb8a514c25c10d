"""Options every command shares (docs/conventions.md), and the error contract of the CLIs.

Exit codes: 0 success, 1 a run failed or was interrupted (any error at run time), 2 bad input
(an InputError: the one type validation raises).
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Callable

from controllers import CONTROLLERS
from controllers.closed_loop import START_POSES
from model.dae import JitWarning
from model.disturbances import DISTURBANCE_KINDS
from model.errors import InputError, RunError, RunWarning, one_line_warning
from model.robot import DeltaRobot
from model.scenarios import SCENARIOS
from model.trajectories import DEFAULT_TRAJECTORY, TRAJECTORY_CHOICES, Trajectory, check_path, resolve_trajectory

from .requirements import EXAMPLE, Requirement, load_requirements, parse_requirement


def add_run_options(ap: argparse.ArgumentParser, seed: bool = True) -> None:
    """The options every simulating command shares; seed=False where the command has its own --seed."""
    g = ap.add_argument_group("run conditions")
    add_trajectory_options(g, None, replay=True)
    g.add_argument("--start", default=None, choices=START_POSES,
                   help="home: at rest at (0, 0, -0.7) m; reference: on the reference at t = 0 (default: the gains "
                        "YAML's recorded start, else home)")
    g.add_argument("--disturbance", default="scenario", choices=("scenario",) + DISTURBANCE_KINDS,
                   help="replace the scenario's own joint-torque disturbance (scenario: keep it)")
    if seed:
        g.add_argument("--seed", type=int, default=None, help="seed (random disturbance, samplers; default none)")
    g.add_argument("--disturbance-scale", type=float, default=None, metavar="FACTOR",
                   help="amplitude factor of the disturbance (default: the gains YAML's, else 1)")
    add_drive_options(ap)


PICK_FLAGS = {"cycle_time": "--cycle-time", "pick": "--pick", "dwell": "--dwell"}


def add_trajectory_options(g, default: str | None = DEFAULT_TRAJECTORY, dest: str = "trajectory",
                           replay: bool = False) -> None:
    """--trajectory NAME|FILE.csv and the pick cycle's --cycle-time, --pick and --dwell (docs/motion.md).
    replay: the command replays a gains YAML, whose recorded path is the default."""
    when = ("default: the gains YAML's recorded path, else " + DEFAULT_TRAJECTORY) if replay else \
        f"default: {default}"
    g.add_argument("--trajectory", dest=dest, default=default, metavar="NAME|FILE.csv",
                   help=f"reference path: {', '.join(TRAJECTORY_CHOICES)} (the pick-and-place cycle), or a CSV "
                        f"file with columns t,x,y,z in s and m ({when})")
    g.add_argument("--cycle-time", dest=f"{dest}_cycle_time", type=float, default=None, metavar="S",
                   help="pick cycle: period in s, both dwells included (default 1.0)")
    g.add_argument("--pick", dest=f"{dest}_pick", default=None, metavar="UP,ACROSS,DOWN",
                   help="pick cycle: strokes in mm (default 25,305,25)")
    g.add_argument("--dwell", dest=f"{dest}_dwell", type=float, default=None, metavar="S",
                   help="pick cycle: rest at the place and at the pick point in s (default 0.1)")


def replay_path(a: argparse.Namespace, gf=None, path: str = "") -> None:
    """Set the replay's conditions: the flags where given, else what the gains YAML `gf` records, else the
    defaults. a.trajectory and a.start (figure8 from home; a path file is read and checked here), and where the
    command has them, a.disturbance_scale (1) and the drive options of a.scenario: the YAML's recorded drive and
    loop settings for that scenario (a.replayed_drive lists those taken from the file, for the note)."""
    from .gains_io import recorded_drive, recorded_start, recorded_trajectory

    a.trajectory = read_trajectory(a, recorded=recorded_trajectory(gf, path))
    if a.start is None:
        a.start = recorded_start(gf, path) or "home"
    if hasattr(a, "disturbance_scale") and a.disturbance_scale is None:
        scale = gf.tuned.get("disturbance_scale") if gf is not None else None
        a.disturbance_scale = 1.0 if scale is None else float(scale)
    a.replayed_drive = {}
    flags = [k for k in (*DRIVE_OPTIONS, "delay") if hasattr(a, f"drive_{k}")]
    if flags and isinstance(getattr(a, "scenario", None), int):
        a.recorded_drive = recorded_drive(gf, a.scenario, flags)
        for k, v in a.recorded_drive.items():
            if getattr(a, f"drive_{k}") is None:
                setattr(a, f"drive_{k}", v)
                a.replayed_drive[k] = v


def read_trajectory(a: argparse.Namespace, dest: str = "trajectory", recorded: object = None) -> Trajectory:
    """The trajectory the options describe; `recorded` (a YAML's) where --trajectory is not given. A bad value
    raises InputError naming the flag."""
    pick = {"cycle_time": getattr(a, f"{dest}_cycle_time", None), "dwell": getattr(a, f"{dest}_dwell", None)}
    strokes = getattr(a, f"{dest}_pick", None)
    if strokes is not None:
        try:
            up, across, down = (float(v) * 1e-3 for v in str(strokes).split(","))
        except ValueError:
            raise InputError(f"--pick: expected UP,ACROSS,DOWN in mm, e.g. 25,305,25, got {strokes!r}") from None
        pick.update(up=up, across=across, down=down)
    value = getattr(a, dest)
    if value is None:
        value = recorded if recorded is not None else DEFAULT_TRAJECTORY
    try:
        traj = resolve_trajectory(value, "--trajectory", **pick)
        if not isinstance(traj, str):  # at load, on the paper's robot (a run checks its own plant again)
            check_path(traj, DeltaRobot(), math.inf)
        return traj
    except InputError as exc:
        text = str(exc)
        for field_name, flag in (("cycle_time", "--cycle-time"), ("dwell", "--dwell"),
                                 ("up", "--pick"), ("across", "--pick"), ("down", "--pick")):
            if text.startswith(f"{field_name}:") or text.startswith(f"{field_name},"):
                text = flag + text[len(field_name):]
        if text.startswith("trajectory"):
            text = "--" + text
        raise InputError(text) from None


DRIVE_OPTIONS = {  # CLI flag -> (type, metavar, help); each overrides the scenario's own value
    "tau_max": (float, "NM", "N m, per-joint torque saturation"),
    "sample_rate": (float, "HZ", "Hz, sampled-data control with zero-order hold (builds the sampled loop)"),
    "noise_sigma": (float, "RAD", "rad, Gaussian noise on measured theta (sampled loop)"),
    "noise_seed": (int, "SEED", "seed of the measurement noise"),
    "encoder_counts": (int, "COUNTS", "encoder counts per revolution (sampled loop)"),
    "velocity": (str, "{plant,difference}", "theta' the law sees: the plant's, or the filtered difference "
                                             "(sampled loop)"),
    "m_load": (float, "KG", "kg, plant payload unknown to the controller"),
    "viscous": (float, "NMS", "N m s/rad, joint viscous friction"),
    "coulomb": (float, "NM", "N m, joint Coulomb friction (tanh-smoothed)"),
    "v_max": (float, "RAD_S", "rad/s, drive velocity limit"),
    "soft_start": (float, "S", "s, quintic approach from home before the path"),
}


def add_drive_options(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("drive (each overrides the scenario's own value; default: what a gains YAML records "
                              "for the scenario, else the scenario's)")
    for name, (typ, metavar, help_) in DRIVE_OPTIONS.items():
        g.add_argument("--" + name.replace("_", "-"), dest=f"drive_{name}", type=typ, default=None, metavar=metavar,
                       help=help_)
    g.add_argument("--delay", dest="drive_delay", action=argparse.BooleanOptionalAction, default=None,
                   help="one-sample computation delay (sampled mode)")


def drive_overrides(a: argparse.Namespace) -> dict:
    return {k.removeprefix("drive_"): v for k, v in vars(a).items() if k.startswith("drive_") and v is not None}


REQUIREMENTS_GROUP = "requirements (per joint and scenario; default: no worse than the default gains)"


def add_requirement_options(g, text_dest: str = "require", files_dest: str = "requirements", note: str = "") -> None:
    """--require (repeatable) and --requirements FILE.yaml (repeatable) on `g`, a parser or its group
    (REQUIREMENTS_GROUP); note: added to --require's help. Read them with `parse_requirements`."""
    g.add_argument("--require", dest=text_dest, action="append", default=[], metavar="REQ",
                   help=f"a requirement, repeatable; metrics conv [s], rms [rad], peak [N m], chatter [N m/s] "
                        f"({EXAMPLE}){note}")
    g.add_argument("--requirements", dest=files_dest, action="append", default=[], metavar="FILE.yaml",
                   help="a YAML file 'require: [rms<=0.2mrad, ...]', repeatable")


def parse_requirements(texts: list[str], files: list[str]) -> tuple[Requirement, ...]:
    """The requirements of --requirements files, then of --require texts; errors name the flag."""
    reqs = [r for f in files for r in load_requirements(f, "--requirements")]
    return tuple(reqs + [parse_requirement(t, "--require") for t in texts])


def controller_arg(ap: argparse.ArgumentParser, default: str | None = "bsmc", help_: str = "control law") -> None:
    ap.add_argument("--controller", default=default, choices=list(CONTROLLERS), help=help_)


def scenario_choices() -> list[int]:
    return sorted(SCENARIOS)


def parse_scenario(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a scenario number, got {text!r}") from None
    if n not in SCENARIOS:
        raise argparse.ArgumentTypeError(
            f"scenario {n} does not exist (expected one of {', '.join(map(str, scenario_choices()))})"
        )
    return n


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows every real default; None and False mean "not given" and are not shown."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False or action.default == argparse.SUPPRESS \
                or "default" in (action.help or ""):
            return action.help or ""
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports bad input in one line with exit code 2, and shows defaults in --help."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def as_flags(exc: InputError | RunError) -> str:
    """The message with the fields it names said as flags: a field name_x is the flag --name-x. A command whose
    flags differ from that says its own first (tuning.search.said_in)."""
    return exc.in_terms({n: "--" + n.replace("_", "-") for n in exc.names if not n.startswith("-")})


def run_cli(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Map exceptions to one-line messages: bad input -> 2, failed run -> 1; warnings print as one line."""
    with warnings.catch_warnings():
        warnings.showwarning = one_line_warning
        # the tool's own notes are output, as they were when they were prints: every one shown, whatever the
        # interpreter's warning options (-W, PYTHONWARNINGS) say
        for category in (RunWarning, JitWarning):
            warnings.simplefilter("always", category)
        return _run(main, argv)


def _run(main: Callable[[list[str] | None], int], argv: list[str] | None) -> int:
    try:
        return main(argv)
    except InputError as exc:  # validation: parameters, gains, drive, requirements, storage URLs, output paths
        print(f"error: {as_flags(exc)}", file=sys.stderr)
        return 2
    except RunError as exc:  # a failed run, an unreachable storage: the message says which
        print(f"error: {as_flags(exc)}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as exc:  # anything else at run time (a full disk, ...): named by its type
        print(f"error: {exc.__class__.__name__}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 1
    except Exception as exc:  # no raw traceback reaches the user
        print(f"internal error: {exc.__class__.__name__}: {exc}", file=sys.stderr)
        return 1
