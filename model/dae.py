"""The two DAE formulations of the Delta dynamics (docs/model.md), both index 1 for IDAS.

A formulation knows its states and builds residuals for any torque and
disturbance expression, so the same class serves open-loop runs here and the
closed loop in `controllers`. Shapes: theta, dtheta, tau, d are (3,); units rad,
rad/s, N m.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import shlex
import shutil
import sys
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import InputError
from .interrupt import run_to_end
from .jit_cache import INTERRUPTED as JIT_INTERRUPTED
from .robot import DeltaRobot


class Formulation:
    """Common interface: `dae(x, z, tau, d) -> (ode, alg)` and consistent initial values."""

    name: str
    nx: int
    nz: int
    i_theta: slice  # where theta sits in x
    i_dtheta: slice  # where theta' sits in x

    def __init__(self, robot: DeltaRobot) -> None:
        self.robot = robot
        x = ca.SX.sym("x", self.nx)
        z = ca.SX.sym("z", self.nz)
        tau = ca.SX.sym("tau", 3)
        d = ca.SX.sym("d", 3)
        ode, alg = self.dae(x, z, tau, d)
        self.ode = ca.Function("ode", [x, z, tau, d], [ode], ["x", "z", "tau", "d"], ["xdot"])
        self.alg = ca.Function("alg", [x, z, tau, d], [alg], ["x", "z", "tau", "d"], ["alg"])
        phys = ca.SX.sym("phys", 3)
        self.alg_phys = ca.Function("alg_phys", [x, z, tau, d, phys], [self.dae(x, z, tau, d, phys)[1]],
                                    ["x", "z", "tau", "d", "phys"], ["alg"])

    def dae(self, x: ca.SX, z: ca.SX, tau: ca.SX, d: ca.SX, phys=None) -> tuple[ca.SX, ca.SX]:
        """(ode, alg); phys: [arm inertia, platform mass, arm gravity], symbolic or None (the params')."""
        raise NotImplementedError

    def _phys(self, phys):
        return self.robot.phys_vector() if phys is None else phys

    def joints(self, x: ca.SX) -> tuple[ca.SX, ca.SX]:
        """theta, dtheta: the measured joint states, as slices of x (symbolic or numeric)."""
        return x[self.i_theta], x[self.i_dtheta]

    def platform(self, x: ca.SX | np.ndarray, z: ca.SX | np.ndarray) -> ca.SX | np.ndarray:
        raise NotImplementedError

    def initial(
        self, theta0: np.ndarray, dtheta0: np.ndarray, tau0: np.ndarray | None = None, d0: np.ndarray | None = None,
        phys: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class ReducedDAE(Formulation):
    """x = [theta, theta'] (6), z = p (3): Mbar theta'' + Cbar theta' + gbar + d = tau, f(theta, p) = 0."""

    name = "reduced"
    nx = 6
    nz = 3
    i_theta = slice(0, 3)
    i_dtheta = slice(3, 6)

    def dae(self, x, z, tau, d, phys=None):
        theta, dtheta = x[0:3], x[3:6]
        return self.joint_ode(theta, dtheta, z, tau, d, phys), self.robot.constraint(theta, z)

    def joint_ode(self, theta, dtheta, p, tau, d, phys=None):
        """[theta'; theta''] from Mbar theta'' = tau - d - gbar - Cbar theta' at platform p."""
        mbar, cbar, gbar, _ = self.robot.reduced_phys(theta, dtheta, p, self._phys(phys))
        return ca.vertcat(dtheta, ca.solve(mbar, tau - d - gbar - cbar))

    def platform(self, x, z):
        return z

    def initial(self, theta0, dtheta0, tau0=None, d0=None, phys=None):
        theta0 = np.asarray(theta0, float).ravel()
        p0 = self.robot.forward_kinematics(theta0)
        return np.concatenate([theta0, np.asarray(dtheta0, float).ravel()]), p0


class LagrangeDAE(Formulation):
    """x = [s, s'] (12) with s = (theta, p), z = lambda (3): M s'' = tau - g - Phi^T lambda - d (eq. 9).

    Index 3 as written; the constraint is imposed at acceleration level with
    Baumgarte stabilisation f'' + 2 a f' + b^2 f = 0, which makes lambda an
    index-1 algebraic variable and pulls drift back to zero.
    """

    name = "lagrange"
    nx = 12
    nz = 3
    i_theta = slice(0, 3)
    i_dtheta = slice(6, 9)

    def __init__(self, robot: DeltaRobot, baumgarte: float = 40.0) -> None:
        # 1/s, critically damped drift rate. Measured on the free fall from home at
        # reltol 1e-8 (max |f| over 0.4 s): 20 -> 1.0e-8, 40 -> 5.6e-9, 80 -> 3.6e-8.
        self.baumgarte = float(baumgarte)
        super().__init__(robot)

    def dae(self, x, z, tau, d, phys=None):
        P = self.robot.params
        m_a, m_p, k_g = (self._phys(phys)[i] for i in range(3))
        s, sdot = x[0:6], x[6:12]
        theta, p = s[0:3], s[3:6]
        f = self.robot.constraint(theta, p)
        phi = ca.horzcat(self.robot.phi_a(theta, p), self.robot.phi_p(theta, p))
        minv = ca.vertcat(ca.repmat(1.0 / m_a, 3, 1), ca.repmat(1.0 / m_p, 3, 1))
        g_s = ca.vertcat(-k_g * ca.cos(theta), 0.0, 0.0, m_p * P.g)
        q = ca.vertcat(tau - d, ca.DM.zeros(3)) - g_s
        sddot = minv * (q - phi.T @ z)
        phidot_sdot = ca.jtimes(phi @ sdot, s, sdot)
        w = self.baumgarte
        alg = phi @ sddot + phidot_sdot + 2.0 * w * (phi @ sdot) + w**2 * f
        return ca.vertcat(sdot, sddot), alg

    def platform(self, x, z):
        return x[3:6]

    def initial(self, theta0, dtheta0, tau0=None, d0=None, phys=None):
        theta0 = np.asarray(theta0, float).ravel()
        dtheta0 = np.asarray(dtheta0, float).ravel()
        p0 = self.robot.forward_kinematics(theta0)
        J = np.asarray(self.robot.reduced(theta0, dtheta0, p0)[3])
        x0 = np.concatenate([theta0, p0, dtheta0, J @ dtheta0])
        tau0 = np.zeros(3) if tau0 is None else np.asarray(tau0, float).ravel()
        d0 = np.zeros(3) if d0 is None else np.asarray(d0, float).ravel()
        # alg is affine in lambda: solve it exactly.
        lam = ca.SX.sym("lam", 3)
        phys = self.robot.phys_vector() if phys is None else np.asarray(phys, float)
        res = self.alg_phys(x0, lam, tau0, d0, phys)
        A = ca.Function("A", [lam], [ca.jacobian(res, lam)])(np.zeros(3))
        b = np.asarray(ca.Function("b", [lam], [res])(np.zeros(3))).ravel()
        return x0, -np.linalg.solve(np.asarray(A), b)


class ReducedODE(ReducedDAE):
    """The reduced model with p eliminated by closed-form forward kinematics: x = [theta, theta'] (6),
    no algebraic states; integrated with CVODES. Same model as ReducedDAE, fewer unknowns
    (a speed switch: about half the run time; `python -m studies.bench` measures both)."""

    name = "ode"
    nz = 0

    def dae(self, x, z, tau, d, phys=None):
        theta, dtheta = x[0:3], x[3:6]
        return self.joint_ode(theta, dtheta, self.robot.fk(theta), tau, d, phys), ca.SX(0, 1)

    def platform(self, x, z):
        th = x[0:3]
        return self.robot.fk(th) if isinstance(x, (ca.SX, ca.MX)) else np.asarray(self.robot.fk(th)).ravel()

    def initial(self, theta0, dtheta0, tau0=None, d0=None, phys=None):
        return np.concatenate([np.asarray(theta0, float).ravel(), np.asarray(dtheta0, float).ravel()]), np.zeros(0)


FORMULATIONS: dict[str, type[Formulation]] = {"reduced": ReducedDAE, "lagrange": LagrangeDAE, "ode": ReducedODE}


def make_formulation(name: str, robot: DeltaRobot) -> Formulation:
    try:
        return FORMULATIONS[name](robot)
    except KeyError:
        raise InputError(f"formulation: unknown {name!r}, expected one of {', '.join(FORMULATIONS)}") from None


@dataclass(frozen=True)
class IntegratorOptions:
    """IDAS settings shared by open- and closed-loop runs."""

    reltol: float = 1e-8
    abstol: float = 1e-10
    max_num_steps: int = 100_000  # per output interval (IDAS counts per call to IDASolve)
    jit: bool = True  # compile the DAE with the machine's C compiler; off, with one warning, without one
    warnings: bool = False  # let SUNDIALS report its warnings; the closed loop counts them into the result

    def __post_init__(self) -> None:
        for name in ("reltol", "abstol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 < v < 1.0):
                raise InputError(f"{name}: expected a tolerance in (0, 1), got {v!r}")
        if int(self.max_num_steps) < 1:
            raise InputError(f"max_num_steps: expected >= 1, got {self.max_num_steps!r}")

    def casadi(self, jit: bool | None = None) -> dict:
        opts = {
            "abstol": self.abstol,
            "reltol": self.reltol,
            "max_num_steps": int(self.max_num_steps),
            "calc_ic": True,  # IDAS derives consistent xdot0; CasADi otherwise starts from xdot = 0
            # off: failures raise SimulationError with the reason; on: the closed loop collects them
            "disable_internal_warnings": not self.warnings,
        }
        if self.jit if jit is None else jit:
            # -O1: compiles in half the time of -O2 for the same run time (README,
            # Benchmarks). The compiler goes through jit_cache.py, which keeps the
            # objects on disk.
            opts.update({
                "jit": True, "compiler": "shell", "jit_temp_suffix": False, "jit_cleanup": False,
                "jit_options": {
                    "cleanup": False,  # the folder goes at exit (_jit_dir); CasADi would race us
                    "compiler": jit_cache_command(), "linker": jit_cache_command(),
                    "flags": ["-O1"], "verbose": False, "directory": _jit_dir(),
                },
            })
        return opts


JIT_CACHE_SCRIPT = Path(__file__).with_name("jit_cache.py")


def jit_cache_command() -> str:
    """The compiler and linker command CasADi runs: jit_cache.py in front of gcc. -I -S: no site, no user path, so
    it starts in milliseconds (CasADi's system() ignores SIGINT while it runs)."""
    return f"{shlex.quote(sys.executable)} -I -S {shlex.quote(str(JIT_CACHE_SCRIPT))} gcc"
_JIT_ROOT: str | None = None


def _jit_dir() -> str:
    """A fresh folder per integrator for CasADi's generated source: its file name is fixed
    (so the text, and the cache key, are reproducible) and must not clash."""
    global _JIT_ROOT
    if _JIT_ROOT is None or not os.path.isdir(_JIT_ROOT):
        _JIT_ROOT = tempfile.mkdtemp(prefix="delta-jit-")
        atexit.register(shutil.rmtree, _JIT_ROOT, True)
    return tempfile.mkdtemp(dir=_JIT_ROOT) + os.sep


def c_compiler_available() -> bool:
    return shutil.which("gcc") is not None


_CLONE_FS = 0x00000200  # unshare(2): this thread's cwd, root and umask no longer shared with the process


_LIBC: list = []  # ctypes' handle of the C library, loaded on the first build
_SHARED_CWD_LOCK = threading.Lock()  # where a thread cannot have its own folder: one build at a time


def _own_cwd() -> bool:
    """Give the calling thread a working folder of its own (Linux); False where that is not possible (another
    system, or a container whose seccomp profile refuses unshare)."""
    try:
        if not _LIBC:
            _LIBC.append(ctypes.CDLL(None, use_errno=True))
        return _LIBC[0].unshare(_CLONE_FS) == 0
    except (OSError, AttributeError):
        return False


def in_folder(folder: str | os.PathLike, fn, *args, **kwargs):
    """fn(*args, **kwargs) with `folder` as its working folder, leaving the caller's (and every other thread's)
    working folder alone.

    CasADi writes an integrator's generated C source (jit_tmp.c) into the current folder whatever its JIT folder
    option says, and so do the derivative integrators it builds for a Jacobian or sensitivities. The call runs in
    a short-lived thread whose working folder is its own (unshare CLONE_FS); its result or exception is the
    caller's. Where a thread cannot have its own folder (not Linux, or unshare refused), the process changes folder
    for the call, one such call at a time, and a JitWarning says so once.

    Returns
    -------
    object
        What fn returns.
    """
    out: dict = {}

    def body() -> None:
        try:
            if not _own_cwd():
                out["shared"] = True
                return
            os.chdir(folder)
            out["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller
            out["error"] = exc

    # a Ctrl-C meanwhile is raised once the build is done: it must not go on beside the caller
    run_to_end(body, "delta-jit-build")
    if out.get("shared"):
        _warn_once("cwd", "this system gives no thread a working folder of its own (unshare(CLONE_FS)): the JIT "
                          "build changes the process's working folder while it runs, one build at a time")
        with _SHARED_CWD_LOCK, contextlib.chdir(folder):
            return fn(*args, **kwargs)
    if "error" in out:
        raise out["error"]
    return out["value"]


def in_scratch(fn, *args, prefix: str = "delta-", **kwargs):
    """fn(*args, **kwargs) in a fresh temporary working folder, removed afterwards (see `in_folder`). Build the
    functions that hold derivatives of an integrator (a Jacobian, forward or reverse sensitivities) this way: CasADi
    JIT-compiles the derivative integrators as it builds them, outside make_integrator."""
    with tempfile.TemporaryDirectory(prefix=prefix) as folder:
        return in_folder(folder, fn, *args, **kwargs)


def compiled(f: ca.Function, options: IntegratorOptions) -> ca.Function:
    """f compiled like the integrators (same cache), or f itself when that is off or fails."""
    if options.jit and c_compiler_available():
        jit = {k: v for k, v in options.casadi(jit=True).items()
               if k in ("jit", "compiler", "jit_temp_suffix", "jit_cleanup", "jit_options")}
        def build():
            return in_folder(jit["jit_options"]["directory"], ca.Function, f.name(), f.sx_in(), f.call(f.sx_in()),
                             f.name_in(), f.name_out(), jit)

        try:
            return build()
        except RuntimeError:
            _jit_failed(f.name(), jit["jit_options"]["directory"], build)
    else:
        _jit_off(options)
    return f


_WARNED: set[str] = set()


class JitWarning(RuntimeWarning):
    """The JIT was asked for but is not used: no C compiler, or a compilation failed (the graph runs interpreted)."""


def _warn_once(key: str, text: str) -> None:
    if key not in _WARNED:  # once per process, not per build
        _WARNED.add(key)
        warnings.warn(text, JitWarning, stacklevel=4)


def _jit_off(options: IntegratorOptions) -> None:
    if options.jit:  # asked for, but no compiler: say so once per process (4.5x slower)
        _warn_once("nocc", "no C compiler (gcc) found: CasADi graphs run interpreted, about 4.5x slower")


def _jit_failed(name: str, folder: str, retry=None):
    """A failed JIT build: a Ctrl-C that killed the compiler (jit_cache.py left its mark) is raised as one. Else
    the build is tried once more (`retry`): a compiler that fails is deterministic, so a retry that succeeds means
    the first was cut short (a Ctrl-C that ended the compiler before its wrapper could mark it) and that is raised
    as an interrupt too. A second failure falls back to the interpreted graph, said once (returns None)."""
    if os.path.exists(os.path.join(folder, JIT_INTERRUPTED)):
        raise KeyboardInterrupt(f"the JIT build of {name!r} was interrupted")
    if retry is not None:
        try:
            retry()
        except RuntimeError:
            pass
        else:
            raise KeyboardInterrupt(f"the JIT build of {name!r} was interrupted")
    _warn_once("fail", f"JIT compilation of {name!r} failed: running interpreted, about 4.5x slower")
    return None


def jit_status(options: IntegratorOptions | None = None) -> str:
    """One line for benchmark headers: on, off (asked), off (no compiler), and any failure so far."""
    options = options or IntegratorOptions()
    state = "off (asked)" if not options.jit else "on" if c_compiler_available() else "off (no C compiler)"
    return f"JIT {state}" + ("; a compilation failed and fell back" if "fail" in _WARNED else "")


def make_integrator(name: str, dae: dict, grid: list[float], options: IntegratorOptions) -> ca.Function:
    """IDAS (CVODES when there are no algebraic states) on [0, grid[-1]] with outputs at
    grid; falls back to the interpreted graph when JIT is off, there is no compiler, or
    compilation fails."""
    solver = "idas" if dae["z"].numel() > 0 else "cvodes"

    def opts(jit: bool) -> dict:
        o = options.casadi(jit=jit)
        if solver == "cvodes":
            o.pop("calc_ic")
        return o

    if options.jit and c_compiler_available():
        o = opts(True)

        def build():
            return in_folder(o["jit_options"]["directory"], ca.integrator, name, solver, dae, 0.0, grid, o)

        try:
            return build()
        except RuntimeError:
            _jit_failed(name, o["jit_options"]["directory"], build)
    else:
        _jit_off(options)
    return ca.integrator(name, solver, dae, 0.0, grid, opts(False))
