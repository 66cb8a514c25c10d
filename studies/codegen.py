"""`python -m studies.codegen`: a tuned control law as self-contained C code for a drive.

    python -m studies.codegen --gains G.yaml --out DIR        # the YAML's controller, gains, reference and model
    python -m studies.codegen --controller bsmc-lyap --out DIR  # that controller's default gains

writes DIR/delta_<name>_law.c and .h (CasADi's code generator; `-` in the name becomes `_`) and an example
DIR/delta_<name>_main.c, and prints the one-line cc command that builds the example. The generated function
`delta_<name>_law` holds the law with its nominal model, forward kinematics and reference trajectory; it needs
only libm (no CasADi at run time, no malloc). Its header documents every input and output (order, size,
units), the gains and model it was made from, what it returns near a singular pose (NaN) and, for a law with
states, how to step them. docs/codegen.md says how it is checked and what a call costs.
"""

from __future__ import annotations

import contextlib
import copy
import datetime
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from controllers import CONTROLLERS, Controller, Gains, get_controller
from model import DeltaParams, DeltaRobot
from model.errors import InputError
from model.motion import PickCycle, TablePath
from model.params import new_file_mode
from model.robot import SINGULAR_COND
from model.trajectories import DEFAULT_TRAJECTORY, make_reference
from tuning.cli import ArgumentParser, controller_arg, run_cli
from tuning.gains_io import GainsFileError, load_gains, recorded_trajectory
from tuning.paths import check_output_dir

# CasADi's code generator, for a drive: a header; no memory interface (with_mem would need casadi/mem.h and
# malloc); no main or MEX entry; every intermediate in the caller's work array w instead of on the stack
# (avoid_stack), so that the sizes of the generated _work function are all the memory a call touches; the helper
# functions (casadi_sq, ...) static, so that several generated laws link into one binary.
CODEGEN_OPTIONS = {"with_header": True, "with_mem": False, "main": False, "mex": False, "avoid_stack": True,
                   "static_aux": True, "casadi_real": "double", "casadi_int": "long long int"}
CC_FLAGS = ("-O2", "-std=c99")  # the example's, the tests' and the timing's flags
DEMO_SAMPLES = 5  # samples the example main.c evaluates
DEFAULT_RATE = 1000.0  # Hz, the sample period the example steps xc with when the YAML records none


def c_name(controller: str) -> str:
    """The generated function's (and files') name: delta_<controller>_law with `-` replaced by `_`.

    Parameters
    ----------
    controller : str
        A controller name.

    Returns
    -------
    str
    """
    return f"delta_{controller.replace('-', '_')}_law"


def find_compiler() -> str | None:
    """The machine's C compiler (cc, else gcc), or None."""
    return shutil.which("cc") or shutil.which("gcc")


@dataclass(frozen=True)
class LawSpec:
    """What a generated law is made from: the controller, its gains, reference and nominal model.

    Parameters
    ----------
    controller : str
        A name of `controllers.CONTROLLERS`.
    gains : Gains
        The controller's gains.
    params : DeltaParams
        The law's nominal model.
    trajectory : str
        The reference path (`model.trajectories.TRAJECTORIES`).
    soft_start : float or None
        s of quintic approach from home before the path; None: none.
    source : str
        Where the gains come from (a YAML path, or the defaults), for the header.
    tuned : mapping
        The YAML's `tuned` section (empty for default gains).
    model_from_yaml : bool
        The YAML recorded the model (else the paper's is used).
    """

    controller: str
    gains: Gains
    params: DeltaParams = field(default_factory=DeltaParams)
    trajectory: str = DEFAULT_TRAJECTORY
    soft_start: float | None = None
    source: str = "default gains"
    tuned: Mapping[str, Any] = field(default_factory=dict)
    model_from_yaml: bool = False

    @property
    def controller_cls(self) -> type[Controller]:
        return get_controller(self.controller)

    @property
    def name(self) -> str:
        return c_name(self.controller)

    @property
    def sample_rate(self) -> float:
        """Hz: the rate the YAML's scenarios ran at (the first sampled one), else DEFAULT_RATE."""
        for s in (self.tuned.get("settings") or {}).values():
            if isinstance(s, Mapping) and s.get("sample_rate"):
                return float(s["sample_rate"])
        return DEFAULT_RATE

    @classmethod
    def default(cls, controller: str) -> LawSpec:
        """A controller's default gains on the paper's model and the default reference.

        Raises
        ------
        InputError
            An unknown controller.
        """
        c = get_controller(controller)
        return cls(c.name, c.default_gains())

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str], controller: str | None = None) -> LawSpec:
        """The YAML's controller, gains, `tuned.trajectory`, `tuned.settings` (soft start) and `model`.

        Parameters
        ----------
        path : path-like
            A gains YAML as `tuning.search` exports it.
        controller : str, optional
            The controller the caller expects (None: any).

        Returns
        -------
        LawSpec

        Raises
        ------
        GainsFileError
            The file does not validate, holds another controller's gains, or records a trajectory or soft
            starts that cannot make one reference.
        """
        gf = load_gains(path, controller=controller)
        tuned = dict(gf.tuned)
        trajectory = recorded_trajectory(gf, path) or DEFAULT_TRAJECTORY
        settings = tuned.get("settings") or {}
        if not isinstance(settings, Mapping):
            raise GainsFileError(f"{path}: tuned.settings: expected a mapping of scenario -> settings")
        starts = {s.get("soft_start") if isinstance(s, Mapping) else None for s in settings.values()}
        if len(starts) > 1:  # one generated law has one reference
            shown = ", ".join(f"{k}: {v.get('soft_start') if isinstance(v, Mapping) else None}"
                              for k, v in settings.items())
            raise GainsFileError(f"{path}: tuned.settings: the scenarios' soft starts differ ({shown}); "
                                 "one law has one reference")
        soft = starts.pop() if starts else None
        if soft is not None and (isinstance(soft, bool) or not isinstance(soft, (int, float))
                                 or not (math.isfinite(soft) and soft > 0)):
            raise GainsFileError(f"{path}: tuned.settings.soft_start: expected a positive time in s, got {soft!r}")
        return cls(gf.controller, gf.gains, gf.model or DeltaParams(), trajectory,
                   None if soft is None else float(soft), str(path), tuned, gf.model is not None)


# ---------------------------------------------------------------------------------------------- the Function
def _lam_max(B: ca.SX) -> ca.SX:
    """The largest eigenvalue of a symmetric positive semi-definite 3x3 matrix (trigonometric closed form)."""
    q = ca.trace(B) / 3
    off = B[0, 1] ** 2 + B[0, 2] ** 2 + B[1, 2] ** 2
    pp = ca.sqrt(((B[0, 0] - q) ** 2 + (B[1, 1] - q) ** 2 + (B[2, 2] - q) ** 2 + 2 * off) / 6)
    den = 2 * pp**3
    r = ca.det(B - q * ca.SX.eye(3)) / ca.if_else(den > 0, den, 1.0)
    return ca.if_else(den > 0, q + 2 * pp * ca.cos(ca.acos(ca.fmin(ca.fmax(r, -1.0), 1.0)) / 3), q)


def _adjugate(A: ca.SX) -> ca.SX:
    """adj(A) of a 3x3 matrix, A adj(A) = det(A) I."""
    c = [[A[(i + 1) % 3, (j + 1) % 3] * A[(i + 2) % 3, (j + 2) % 3]
          - A[(i + 1) % 3, (j + 2) % 3] * A[(i + 2) % 3, (j + 1) % 3] for j in range(3)] for i in range(3)]
    return ca.vertcat(*[ca.horzcat(*row) for row in c]).T


def singular_pose(A: ca.SX, limit: float = SINGULAR_COND) -> ca.SX:
    """1 where cond_2(A) > limit (the model's `singularity_measure` on Phi_P), else 0, without an SVD.

    cond_2(A)^2 = sigma_max(A)^2 sigma_max(adj A)^2 / det(A)^2 (the singular values of adj A are the products
    of two of A's), and both sigma_max^2 are largest eigenvalues of 3x3 Gram matrices, which the closed form
    gets to a relative rounding error: the test is lam(A'A) lam(G'G) > limit^2 det(A)^2, with no division, so
    that det(A) = 0 counts as singular.

    Parameters
    ----------
    A : casadi.SX
        3x3.
    limit : float, optional
        The condition number above which the pose is singular.

    Returns
    -------
    casadi.SX
        Scalar 0 or 1.
    """
    G = _adjugate(A)
    return _lam_max(A.T @ A) * _lam_max(G.T @ G) > limit**2 * ca.det(A) ** 2


def input_names(cls: type[Controller], reference_input: bool = False, gains_input: bool = False) -> list[str]:
    """The generated function's inputs, in order.

    Parameters
    ----------
    cls : type[Controller]
        The controller.
    reference_input, gains_input : bool
        As the command's flags.

    Returns
    -------
    list of str
    """
    names = ["theta_d", "dtheta_d", "ddtheta_d"] if reference_input else ["t"]
    names += ["theta", "dtheta"] + (["xc"] if cls.n_state else []) + (["k"] if gains_input else [])
    return names


def make_law(spec: LawSpec) -> Controller:
    """The spec's controller on its nominal model and reference (what the generated code holds).

    Raises
    ------
    InputError
        A reference the model cannot follow.
    """
    robot = DeltaRobot(spec.params)
    return spec.controller_cls(robot, make_reference(spec.trajectory, robot, spec.soft_start))


def law_function(spec: LawSpec, reference_input: bool = False, gains_input: bool = False,
                 law: Controller | None = None) -> ca.Function:
    """The Function the C code is generated from, named `spec.name`.

    Inputs: t (1, s), or with reference_input theta_d, dtheta_d, ddtheta_d (3 each: rad, rad/s, rad/s^2);
    then theta (3, rad), dtheta (3, rad/s); xc (n_state) for a law with states; k (the gain vector) with
    gains_input. Outputs: tau (3, N m), the command before saturation, NaN on all three joints where the law's
    own pose is singular (cond(Phi_P) > SINGULAR_COND at the platform position of its forward kinematics);
    xc_dot (n_state) for a law with states. Elsewhere tau is the law's `dynamics` exactly (the same
    expression graph).

    Parameters
    ----------
    spec : LawSpec
        The controller, gains, reference and model.
    reference_input, gains_input : bool
        The reference, or the gains, as inputs instead of inside the code.
    law : Controller, optional
        `make_law(spec)`, if the caller has it already.

    Returns
    -------
    casadi.Function
        An SX Function.

    Raises
    ------
    InputError
        A reference the model cannot follow (an unknown trajectory, a bad soft start).
    """
    cls = spec.controller_cls
    law = law or make_law(spec)
    robot = law.robot
    theta, dtheta = ca.SX.sym("theta", 3), ca.SX.sym("dtheta", 3)
    xc = ca.SX.sym("xc", cls.n_state)
    k_sym = ca.SX.sym("k", cls.gains_cls.size())
    k = k_sym if gains_input else ca.DM(spec.gains.vector())  # numbers: constants folded into the code
    if reference_input:
        ref = [ca.SX.sym(n, 3) for n in ("theta_d", "dtheta_d", "ddtheta_d")]
        own = copy.copy(law)  # the same law on a stand-in reference that returns the inputs
        own.reference = types.SimpleNamespace(joint=lambda _t: tuple(ref))
        s = own.signals(ca.SX.sym("t"), theta, dtheta)
        kk = cls.gains_cls.symbols(ca.SX(k))
        if cls.n_state:
            s["xc"] = xc
        tau = own.torque(s, kk)
        xc_dot = own.state_rhs(s, kk) if cls.n_state else ca.SX(0, 1)
        head = ref
    else:
        t = ca.SX.sym("t")
        tau, xc_dot = law.dynamics(t, theta, dtheta, xc, k)
        head = [t]
    singular = singular_pose(robot.phi_p(theta, robot.fk(theta)))
    tau = ca.if_else(singular, ca.DM.nan(3, 1), tau)  # if_else_zero pair: exactly tau where regular
    ins = head + [theta, dtheta] + ([xc] if cls.n_state else []) + ([k_sym] if gains_input else [])
    outs, out_names = [tau], ["tau"]
    if cls.n_state:
        outs.append(xc_dot)
        out_names.append("xc_dot")
    return ca.Function(spec.name, ins, outs, input_names(cls, reference_input, gains_input), out_names,
                       {"cse": True})


def loop_law(f: ca.Function, cls: type[Controller]) -> ca.Function:
    """A generated law (or its compiled version, `casadi.external`) with the signature the loops call,
    `Controller.dynamics`: (t, theta, dtheta, xc, k) -> (tau, xc_dot); k is ignored (the gains are in f).

    For `controllers.sampled.SampledLoop(graph, rate, duration, law=...)`. Only for a law made without
    --reference-input and --gains-input.

    Parameters
    ----------
    f : casadi.Function
        Inputs t, theta, dtheta[, xc]; outputs tau[, xc_dot].
    cls : type[Controller]
        Its controller (for the sizes).

    Returns
    -------
    casadi.Function
        An SX Function that calls f.

    Raises
    ------
    InputError
        f has other inputs.
    """
    want = input_names(cls)
    if f.name_in() != want:
        raise InputError(f"law: expected inputs {', '.join(want)}, got {', '.join(f.name_in())}")
    t, theta, dtheta = ca.SX.sym("t"), ca.SX.sym("theta", 3), ca.SX.sym("dtheta", 3)
    xc, k = ca.SX.sym("xc", cls.n_state), ca.SX.sym("k", cls.gains_cls.size())
    res = f(t, theta, dtheta, *([xc] if cls.n_state else []))
    res = res if isinstance(res, (list, tuple)) else [res]
    xc_dot = res[1] if cls.n_state else ca.SX(0, 1)
    return ca.Function(f"{f.name()}_in_loop", [t, theta, dtheta, xc, k], [res[0], xc_dot],
                       ["t", "theta", "dtheta", "xc", "k"], ["tau", "xc_dot"])


# ---------------------------------------------------------------------------------------------- the files
def _fmt(v) -> str:
    """Numbers as C literals that round-trip exactly (Python's shortest repr)."""
    return ", ".join(repr(float(x)) for x in np.atleast_1d(np.asarray(v, float)))


def _comment(lines: Sequence[str]) -> str:
    """A C block comment; a `*/` in the text (a path) cannot end it early."""
    rows = [sub.replace("*/", "* /") for line in lines for sub in line.split("\n")]
    return "/*\n" + "".join(f" * {row}".rstrip() + "\n" for row in rows) + " */\n"


def _io_rows(spec: LawSpec, reference_input: bool, gains_input: bool) -> tuple[list[tuple], list[tuple]]:
    """(name, size, unit, what) of each input and output, in order."""
    cls = spec.controller_cls
    ins: list[tuple] = []
    if reference_input:
        ins += [("theta_d", 3, "rad", "reference joint angles at this sample"),
                ("dtheta_d", 3, "rad/s", "their first time derivative"),
                ("ddtheta_d", 3, "rad/s^2", "their second time derivative")]
    else:
        ins.append(("t", 1, "s", "time on the reference (t = 0: where the reference starts)"))
    ins += [("theta", 3, "rad", "measured joint angles, joints 1-3 (theta_i > 0 lowers arm i)"),
            ("dtheta", 3, "rad/s", "measured (or estimated) joint velocities")]
    if cls.n_state:
        ins.append(("xc", cls.n_state, _state_unit(cls), "the law's own states at this sample (see below)"))
    if gains_input:
        ins.append(("k", cls.gains_cls.size(), "see GAINS", "the gain vector (layout below)"))
    outs = [("tau", 3, "N m", "joint torque command BEFORE saturation; NaN at a singular pose (below)")]
    if cls.n_state:
        outs.append(("xc_dot", cls.n_state, _state_unit(cls, True), "time derivative of xc"))
    return ins, outs


def _state_unit(cls: type[Controller], derivative: bool = False) -> str:
    """xc's unit (or xc_dot's): the super-twisting integral v is in rad/s^2."""
    if cls.name == "stsmc":
        return "rad/s^3" if derivative else "rad/s^2"
    return "see the law"


def _gain_lines(spec: LawSpec, gains_input: bool) -> list[str]:
    cls, g = spec.controller_cls, spec.gains
    lines, off = [], 0
    for n in cls.gains_cls.diagonal:
        where = f"k[{off}..{off + 2}] " if gains_input else ""
        lines.append(f"  {where}{n} = [{_fmt(getattr(g, n))}] {cls.units[n]} (joints 1-3)")
        off += 3
    for n in cls.gains_cls.scalars:
        where = f"k[{off}] " if gains_input else ""
        lines.append(f"  {where}{n} = {float(getattr(g, n))!r} {cls.units[n]}")
        off += 1
    return lines


def _path_origin(trajectory) -> str:
    if isinstance(trajectory, TablePath):
        return (f"a quintic spline through the {len(trajectory.rows)} rows of {trajectory.source or 'a table'}, "
                f"sha256 {trajectory.digest[:12]}..., held at the last row after {trajectory.end_time:g} s")
    if isinstance(trajectory, PickCycle):
        return "the pick-and-place cycle, docs/motion.md"
    return "model/trajectories.py"


def _tuned_lines(spec: LawSpec) -> list[str]:
    t = spec.tuned
    if not t:
        return ["  not tuned: the controller's default gains (docs/controllers.md, \"Gains\")"]
    keys = ("scenarios", "cost", "trajectory", "start", "duration", "max_torque", "trial", "trials_complete")
    lines = [f"  {k}: {t[k].get('name', t[k].get('kind')) if isinstance(t[k], Mapping) else t[k]}"
             for k in keys if k in t]
    for s, d in (t.get("drive") or {}).items():
        lines.append(f"  drive in scenario {s}: " + (", ".join(f"{k}={v}" for k, v in d.items()) or "ideal"))
    for s, d in (t.get("settings") or {}).items():
        lines.append(f"  settings in scenario {s}: " + ", ".join(f"{k}={v}" for k, v in d.items()))
    return lines


def _drive_lines(spec: LawSpec) -> list[str]:
    scen = [int(s) for s in spec.tuned.get("scenarios", [])]
    which = [s for s in scen if s in (3, 4)]
    lines = [
        "Gains tuned for scenarios 3 and 4 assume the drive those scenarios simulate:",
        "  - the law runs at 1 kHz with a one-sample computation delay: the tau computed from the",
        "    measurement of sample k is applied, held constant, over sample k + 1 (zero-order hold);",
        "  - the drive saturates each joint at 30 N m (tau here is the request before that clip);",
        "  - scenario 4 also: dtheta is not measured but a first-order low-pass (100 Hz) of the",
        "    difference (theta_k - theta_{k-1}) / Ts of the measured angles, the angles are quantised by",
        "    a 2^17-count encoder and carry 1e-4 rad noise, and the payload (0.3 kg) is unknown to the law.",
        "  Other delays, limits or velocity estimators change what these gains do.",
    ]
    if which:
        lines.append(f"  These gains were tuned on scenario(s) {', '.join(map(str, scen))}: see Tuned below.")
    elif scen:
        lines.append(f"  These gains were tuned on scenario(s) {', '.join(map(str, scen))}, without those drive "
                     "limits (continuous-time control).")
    return lines


def header_doc(spec: LawSpec, reference_input: bool = False, gains_input: bool = False,
               command: str | None = None, xc0=None) -> str:
    """The comment block that opens the generated header: the interface, the gains, model and reference, the
    drive the gains assume, the singular pose and the law's states.

    Parameters
    ----------
    spec : LawSpec
        What the law is made from.
    reference_input, gains_input : bool
        As the command's flags.
    command : str, optional
        The command line that generated it.
    xc0 : array_like, optional
        The law's initial states (`Controller.initial_xc`; zero when None).

    Returns
    -------
    str
        A C comment.
    """
    cls, name = spec.controller_cls, spec.name
    xc0 = np.zeros(cls.n_state) if xc0 is None else np.asarray(xc0, float)
    ins, outs = _io_rows(spec, reference_input, gains_input)
    P = spec.params
    lines = [
        f"{name}: the {cls.label} control law of the 3-DOF Delta robot",
        f"({cls.description or cls.name}), generated on {datetime.date.today().isoformat()} by CasADi "
        f"{ca.__version__}'s code generator" + (f", with the command\n  {command}" if command else "."),
        "Inside: the law with its nominal model, forward kinematics"
        + (" (the reference is an input)." if reference_input else " and reference trajectory."),
        "Needs only libm (math.h): no CasADi at run time, no malloc, no static state (reentrant).",
        "",
        "CALL",
        f"  int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);",
        "  arg[i] points to input i, res[j] to output j (a null res[j] skips that output); all dense",
        f"  column vectors of casadi_real (double). iw and w: work arrays of {name}_SZ_IW integers and",
        f"  {name}_SZ_W reals (the sizes {name}_work() returns; allocate them once, statically);",
        "  mem: 0. Returns 0. Each concurrent caller needs its own w.",
        "",
        "INPUTS (arg[i], in this order: name, size, unit)",
    ]
    lines += [f"  arg[{i}] {n:<9} {sz:>2}  {u:<9} {what}" for i, (n, sz, u, what) in enumerate(ins)]
    lines += ["", "OUTPUTS (res[j])"]
    lines += [f"  res[{j}] {n:<9} {sz:>2}  {u:<9} {what}" for j, (n, sz, u, what) in enumerate(outs)]
    lines += [
        "",
        "TAU IS THE COMMAND BEFORE SATURATION: clip it to the drive's limit (and apply any velocity limit)",
        "in the drive; the law does not know the limit.",
        "",
        "NEAR A SINGULAR POSE: tau is NaN on all three joints where cond(Phi_P) > "
        f"{SINGULAR_COND:g} (model/robot.py",
        "  SINGULAR_COND) at the platform position of the law's own forward kinematics of theta, and also",
        "  where theta admits no assembly (forward kinematics then returns the flat pose, which is singular).",
        "  There the reduced model divides by a nearly singular Phi_P and no torque is meaningful: test",
        "  isnan(tau[0]) and stop the drive safely. Elsewhere tau is the law itself.",
    ]
    if cls.n_state:
        lines += [
            "",
            f"THE LAW'S STATES xc ({cls.n_state}): start at xc = [{_fmt(xc0)}] and step them once per sample, after",
            "  the call, with the derivative of that same call (explicit Euler, as the workbench's sampled loop):",
            "      xc_{k+1} = xc_k + Ts * xc_dot(t_k, theta_k, dtheta_k, xc_k),   Ts = the sample period",
            f"  (Ts = {1.0 / spec.sample_rate:g} s for the rate the gains were made for). Step xc at every sample,",
            "  also while the command is held by a delay.",
        ]
    lines += [""] + _drive_lines(spec)
    lines += ["", "GAINS" + (" (input k: its layout, and the values the example passes)" if gains_input
                             else " (constants in the code)") + f", from {spec.source}:"]
    lines += _gain_lines(spec, gains_input)
    lines += ["", "REFERENCE" + (" (an input here; the example's samples follow this one):" if reference_input
                                 else ":"),
              f"  trajectory {spec.trajectory} ({_path_origin(spec.trajectory)}), "
              + (f"soft start {spec.soft_start:g} s (quintic approach from home at rest)" if spec.soft_start
                 else "no soft start"),
              "  joint reference by the model's inverse kinematics; t = 0 is the reference's start."]
    lines += ["", "MODEL (the law's nominal DeltaParams, " + ("from the YAML's model):" if spec.model_from_yaml
                                                           else "the paper's):")]
    items = [f"{k} = {[float(x) for x in v] if isinstance(v, list) else float(v)!r}" for k, v in P.to_dict().items()]
    lines += ["  " + ", ".join(items[i:i + 4]) for i in range(0, len(items), 4)]
    lines += ["", "TUNED:"] + _tuned_lines(spec)
    return _comment(lines)


def cc_command(spec: LawSpec, flags: Sequence[str] = CC_FLAGS) -> str:
    """The one-line cc command that builds the example, run in the output folder."""
    return f"cc {' '.join(flags)} -o {demo_name(spec)} {main_file(spec)} {spec.name}.c -lm"


def main_file(spec: LawSpec) -> str:
    """The example's file name, delta_<controller>_main.c (one per law, so that laws share a folder)."""
    return f"{spec.name.removesuffix('_law')}_main.c"


def demo_name(spec: LawSpec) -> str:
    """The example's binary, delta_<controller>_demo."""
    return f"{spec.name.removesuffix('_law')}_demo"


def demo_inputs(spec: LawSpec, law: Controller, reference_input: bool = False,
                gains_input: bool = False) -> list[list[np.ndarray]]:
    """The example's samples: on the reference with a small offset, one per sample period, as the generated
    function's inputs (xc: the initial states; the example steps them)."""
    cls, ref = spec.controller_cls, law.reference
    Ts = 1.0 / spec.sample_rate
    rows = []
    for i in range(DEMO_SAMPLES):
        t = i * Ts
        th, dth, ddth = (np.asarray(v).ravel() for v in ref.joint(t))
        head = [th, dth, ddth] if reference_input else [np.array([t])]
        row = head + [th + np.array([0.01, -0.01, 0.005]), dth]
        if cls.n_state:
            row.append(law.initial_xc())
        if gains_input:
            row.append(spec.gains.vector())
        rows.append(row)
    return rows


def main_source(spec: LawSpec, f: ca.Function, law: Controller, reference_input: bool = False,
                gains_input: bool = False) -> str:
    """The example main.c: evaluates the law at a few samples (stepping xc) and prints every output."""
    cls, name = spec.controller_cls, spec.name
    rows = demo_inputs(spec, law, reference_input, gains_input)
    names = f.name_in()
    sizes = [f.size1_in(i) for i in range(f.n_in())]
    out_sizes = [f.size1_out(j) for j in range(f.n_out())]
    xi = names.index("xc") if "xc" in names else None
    Ts = 1.0 / spec.sample_rate
    decl = []
    for i, (n, sz) in enumerate(zip(names, sizes)):
        if i == xi:
            continue
        vals = ",\n    ".join("{" + _fmt(r[i]) + "}" for r in rows)
        decl.append(f"static const casadi_real {n}_k[N][{sz}] = {{\n    {vals}\n}};")
    out_decl = "\n".join(f"    casadi_real {n}[{sz}];" for n, sz in zip(f.name_out(), out_sizes))
    arg_set = []
    for i, n in enumerate(names):
        arg_set.append(f"        arg[{i}] = {'xc' if i == xi else f'{n}_k[k]'};")
    prints = [f'        printf("t_k %.17g\\n", {"t_k[k][0]" if not reference_input else "k * TS"});']
    for n, sz in zip(f.name_out(), out_sizes):
        prints.append(f'        printf("{n}");')
        prints.append(f'        for (int j = 0; j < {sz}; ++j) printf(" %.17g", {n}[j]);')
        prints.append('        printf("\\n");')
    res_set = "\n".join(f"    res[{j}] = {n};" for j, n in enumerate(f.name_out()))
    xc_lines = ""
    if xi is not None:
        xc_lines = (f"        /* after the call: step the law's states with this sample's derivative */\n"
                    f"        for (int j = 0; j < {cls.n_state}; ++j) xc[j] += TS * xc_dot[j];\n")
    cmd = cc_command(spec)
    xc_decl = (f"    casadi_real xc[{cls.n_state}] = {{{_fmt(law.initial_xc())}}};  /* the law's initial states */"
               if xi is not None else "")
    return f"""/* Example: evaluates {name} at {DEMO_SAMPLES} samples and prints its outputs.
 * Build and run, in this folder:
 *   {cmd} && ./{demo_name(spec)}
 * Generated by python -m studies.codegen (see {name}.h for the inputs, outputs and units). */
#include <math.h>
#include <stdio.h>
#include "{name}.h"

#define N {DEMO_SAMPLES}
#define TS {Ts!r} /* s, the sample period */

{chr(10).join(decl)}

/* the work arrays, sized by the generated header (one element more: C has no empty arrays) */
static casadi_int iw[{name}_SZ_IW + 1];
static casadi_real w[{name}_SZ_W + 1];

int main(void) {{
    const casadi_real* arg[{name}_SZ_ARG];
    casadi_real* res[{name}_SZ_RES];
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
{out_decl}
{xc_decl}
    {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);  /* the sizes the arrays above must have */
    if (sz_arg > {name}_SZ_ARG || sz_res > {name}_SZ_RES || sz_iw > {name}_SZ_IW || sz_w > {name}_SZ_W) {{
        fprintf(stderr, "work arrays too small\\n");
        return 1;
    }}
{res_set}
    for (int k = 0; k < N; ++k) {{
{chr(10).join(arg_set)}
        if ({name}(arg, res, iw, w, 0) != 0) return 1;
        if (isnan(tau[0])) {{
            printf("singular pose: stop the drive\\n");
            return 2;
        }}
{chr(10).join(prints)}
{xc_lines}    }}
    return 0;
}}
"""


def generate(spec: LawSpec, out: str | os.PathLike[str], reference_input: bool = False,
             gains_input: bool = False, command: str | None = None) -> dict[str, Path]:
    """Write out/<name>.c, out/<name>.h and the example out/<name minus _law>_main.c (all three or none).

    Parameters
    ----------
    spec : LawSpec
        What the law is made from.
    out : path-like
        The folder (created if needed).
    reference_input, gains_input : bool
        As the command's flags.
    command : str, optional
        The command line, recorded in the header.

    Returns
    -------
    dict of str to pathlib.Path
        "c", "h", "main".

    Raises
    ------
    InputError
        A reference the model cannot follow.
    OSError
        A file cannot be written.
    """
    law = make_law(spec)
    f = law_function(spec, reference_input, gains_input, law)
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="delta-codegen-") as tmp:  # CasADi writes files, not strings
        cg = ca.CodeGenerator(f"{spec.name}.c", CODEGEN_OPTIONS)
        cg.add(f)
        cg.generate(tmp + os.sep)
        c_text = (Path(tmp) / f"{spec.name}.c").read_text()
        h_text = (Path(tmp) / f"{spec.name}.h").read_text()
    doc = header_doc(spec, reference_input, gains_input, command, law.initial_xc())
    h_text = doc + "#ifndef " + spec.name.upper() + "_H\n#define " + spec.name.upper() + "_H\n" + h_text \
        + "#endif /* " + spec.name.upper() + "_H */\n"
    c_text = f"/* {spec.name}: see {spec.name}.h (inputs, outputs, units, gains, model). */\n" + c_text
    paths = {"c": out / f"{spec.name}.c", "h": out / f"{spec.name}.h", "main": out / main_file(spec)}
    texts = {"h": h_text, "c": c_text, "main": main_source(spec, f, law, reference_input, gains_input)}
    # all three or none: each is written beside its place first, and only then are they moved into place (a full
    # disk on the second must not leave a new header beside an old source)
    out.mkdir(parents=True, exist_ok=True)
    staged: dict[str, Path] = {}
    try:
        for key, text in texts.items():
            fd, tmp = tempfile.mkstemp(dir=out, prefix=f".{paths[key].name}.", suffix=".tmp")
            staged[key] = Path(tmp)
            os.fchmod(fd, new_file_mode())  # mkstemp makes it 0600
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        for key, tmp in staged.items():
            os.replace(tmp, paths[key])
    finally:
        for tmp in staged.values():
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
    return paths


# ---------------------------------------------------------------------------------------------- timing in C
def timing_source(spec: LawSpec, calls: int, states: np.ndarray) -> str:
    """A C main that times `calls` calls of the law one by one (clock_gettime, CLOCK_MONOTONIC) over a table
    of states and prints the median, the 99th percentile and the timer's own median cost, in ns."""
    name, cls = spec.name, spec.controller_cls
    n = len(states)
    table = ",\n    ".join("{" + _fmt(r) + "}" for r in states)
    xc = "    arg[3] = xc;\n" if cls.n_state else ""
    return f"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "{name}.h"

#define CALLS {calls}
#define NS {n}
static const double S[NS][7] = {{
    {table}
}};
static casadi_int iw[{name}_SZ_IW + 1];
static casadi_real w[{name}_SZ_W + 1];
static double dt[CALLS];

static int cmp(const void* a, const void* b) {{
    double x = *(const double*)a, y = *(const double*)b;
    return (x > y) - (x < y);
}}
static double ns(const struct timespec* a, const struct timespec* b) {{
    return (b->tv_sec - a->tv_sec) * 1e9 + (b->tv_nsec - a->tv_nsec);
}}

int main(void) {{
    const casadi_real* arg[{name}_SZ_ARG];
    casadi_real* res[{name}_SZ_RES];
    casadi_real tau[3], xc_dot[3], xc[3] = {{0, 0, 0}};
    struct timespec t0, t1;
    volatile double sink = 0;
    res[0] = tau;
    if ({name}_SZ_RES > 1) res[1] = xc_dot;
{xc}    for (long i = 0; i < 2000 + CALLS; ++i) {{
        const double* s = S[i % NS];
        arg[0] = s; arg[1] = s + 1; arg[2] = s + 4;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        {name}(arg, res, iw, w, 0);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        sink += tau[0];
        if (i >= 2000) dt[i - 2000] = ns(&t0, &t1);  /* the first 2000: warm-up */
    }}
    qsort(dt, CALLS, sizeof(double), cmp);
    double med = dt[CALLS / 2], p99 = dt[(long)(0.99 * CALLS)];
    for (long i = 0; i < CALLS; ++i) {{  /* the timer alone */
        clock_gettime(CLOCK_MONOTONIC, &t0);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        dt[i] = ns(&t0, &t1);
    }}
    qsort(dt, CALLS, sizeof(double), cmp);
    printf("%.1f %.1f %.1f %d\\n", med, p99, dt[CALLS / 2], sink != sink);
    return 0;
}}
"""


def timing_states(spec: LawSpec, n: int = 200) -> np.ndarray:
    """(n, 7) rows (t, theta, dtheta) on the law's reference over 10 s, with a small offset."""
    ref = make_law(spec).reference
    t = np.linspace(0.0, 10.0, n)
    th, dth, _ = (np.asarray(v).T for v in ref.joint.map(n)(t))
    return np.column_stack([t, th + 0.01, dth])


def time_in_c(spec: LawSpec, folder: str | os.PathLike[str], calls: int = 100_000,
              flags: Sequence[str] = CC_FLAGS) -> dict[str, float]:
    """The compiled law's time per call, measured by a C loop (no Python call in the timing).

    Parameters
    ----------
    spec : LawSpec
        The law (generated without --reference-input or --gains-input).
    folder : path-like
        Where the sources and the binary go (the caller's scratch folder).
    calls : int, optional
        Calls timed one by one.
    flags : sequence of str, optional
        The cc flags.

    Returns
    -------
    dict
        median_us, p99_us, timer_us (the timer's own median cost, included in the others), share_of_1ms
        (median / 1 ms), flags.

    Raises
    ------
    RuntimeError
        No C compiler, or the build or the run failed.
    """
    cc = find_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc or gcc) found")
    folder = Path(folder)
    generate(spec, folder)
    (folder / "timing.c").write_text(timing_source(spec, calls, timing_states(spec)))
    exe = folder / "timing"
    subprocess.run([cc, *flags, "-o", str(exe), "timing.c", f"{spec.name}.c", "-lm"], cwd=folder, check=True,
                   capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split()
    med, p99, timer = (float(v) / 1e3 for v in out[:3])
    if out[3] != "0":
        raise RuntimeError(f"{spec.name}: the timed calls returned NaN")
    return {"median_us": med, "p99_us": p99, "timer_us": timer, "share_of_1ms": med / 1e3,
            "flags": " ".join(flags)}


def timing_table(calls: int = 100_000, flags: Sequence[str] = CC_FLAGS) -> list[dict[str, Any]]:
    """`time_in_c` for every controller's default law, one row each (for studies.bench)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="delta-codegen-timing-") as tmp:
        for name in CONTROLLERS:
            r = time_in_c(LawSpec.default(name), Path(tmp) / name.replace("-", "_"), calls, flags)
            rows.append({"controller": name, "median [us]": r["median_us"], "p99 [us]": r["p99_us"],
                         "timer [us]": r["timer_us"], "share of 1 ms [%]": 100 * r["share_of_1ms"],
                         "cc flags": r["flags"]})
    return rows


# ---------------------------------------------------------------------------------------------- the command
def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.codegen", description=__doc__.splitlines()[0])
    controller_arg(ap, default=None, help_="control law (default: the one in --gains); without --gains its "
                                           "default gains")
    ap.add_argument("--gains", help="gains YAML (as exported by tuning.search): its controller, gains, "
                                    "tuned.trajectory, tuned.settings (soft start) and model")
    ap.add_argument("--out", required=True, metavar="DIR", help="folder for the .c, .h and example main")
    ap.add_argument("--gains-input", action="store_true", help="the gains as a last input k instead of constants")
    ap.add_argument("--reference-input", action="store_true",
                    help="theta_d, dtheta_d, ddtheta_d as inputs instead of t (your own path planner)")
    a = ap.parse_args(argv)
    if a.gains:
        spec = LawSpec.from_yaml(a.gains, controller=a.controller)  # a --controller must match the file
    elif a.controller:
        spec = LawSpec.default(a.controller)
    else:
        raise InputError("--controller: give a controller, or --gains with a gains YAML")
    check_output_dir(a.out, "--out")  # before anything is written
    command = "python -m studies.codegen " + " ".join(sys.argv[1:] if argv is None else argv)
    paths = generate(spec, a.out, a.reference_input, a.gains_input, re.sub(r"\s+", " ", command).strip())
    for p in paths.values():
        print(f"wrote {p}")
    print(f"build the example (in {a.out}): {cc_command(spec)}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
