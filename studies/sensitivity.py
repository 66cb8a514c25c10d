"""`python -m studies.sensitivity`: d cost and d RMS per gain and plant parameter, AD checked by central FD.

Derivatives of the cost (ISE) and of the RMS error after 1 s with respect to every gain and plant parameter, by
AD through CVODES, with a central finite-difference check on every row.

Scenarios 1 and 2 only (3 and 4 quantise and add noise: no gradient). Gains in log form, d y / d log k = k dy/dk,
so that rows compare across units; plant parameters in log form too, or, where the nominal value is zero
(payload, friction), per a stated reference size (REFERENCE_SIZES). Only the plant is perturbed: the
controller's model stays the nominal one, as for a real mismatch. Writes a CSV, a Markdown table and a PNG
(gains and plant panels, sorted by magnitude) under --out. docs/sensitivity.md says how to read them.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from controllers import get_controller
from controllers.base import Gains
from controllers.closed_loop import START_POSES, ClosedLoop, SimulationError
from controllers.results import QUAD_NAMES, SETTLE_AFTER
from model.dae import IntegratorOptions, in_scratch
from model.disturbances import DisturbanceSpec
from model.errors import InputError
from model.params import DeltaParams, write_text_atomic
from model.scenarios import LoopSettings, Scenario, get_scenario
from model.trajectories import DEFAULT_TRAJECTORY
from tuning.cli import ArgumentParser, add_trajectory_options, controller_arg, parse_scenario, replay_path, run_cli
from tuning.gains_io import load_gains
from tuning.paths import check_output_dir
from tuning.tables import format_table, to_markdown

SMOOTH_SCENARIOS = (1, 2)  # 3 and 4: sampled, quantised, noisy (and saturated): the cost is not differentiable


@dataclass(frozen=True)
class QuadratureControlled(IntegratorOptions):
    """IntegratorOptions with the quadratures in CVODES's error test (quad_err_con), forward and backward. The
    gradient is a quadrature of the backward problem: without the test its steps follow the adjoint states only
    and miss the sharp tanh(theta' / 0.01 rad/s) of the Coulomb row, which is then 0.5-2.5 % off at reltol 1e-9
    (0.05 % at 1e-11); with it, 6e-5 at 1e-9."""

    def casadi(self, jit: bool | None = None) -> dict:
        return {**super().casadi(jit), "quad_err_con": True}


OPTIONS = QuadratureControlled(reltol=1e-9, abstol=1e-11)  # the AD runs (adjoint CVODES)
# The FD runs: 100 x tighter, so that differences of two runs resolve rows 1e-3 of the panel's largest (at 1e-9,
# PD's plant rows in scenario 1 are lost in the noise); a separate check of the AD's own integration error too.
FD_OPTIONS = QuadratureControlled(reltol=1e-11, abstol=1e-13, max_num_steps=1_000_000)
FD_STEP = 1e-3  # relative central-difference step: measured against 1e-2 (truncation, ~h^2) and 1e-4 (noise, ~1/h),
# whose cost columns differ from it by up to 1e-4 and 2.3e-4 of the panel's largest: both ~2e-5 or less at 1e-3
TOLERANCE = 1e-3  # acceptance: |AD - FD| <= max(TOLERANCE |AD|, TOLERANCE x the largest |AD| of the panel)
# What a parameter whose nominal value is zero is scaled by: d y / d x * size (name -> (size, unit)).
REFERENCE_SIZES = {
    "m_load": (0.1, "kg"),  # a third of the platform mass (0.3 kg); scenario 4 draws up to 0.3 kg
    "disturbance": (1.0, "(the paper profile)"),  # scenario 1 has none: adding the paper's, per unit
    "viscous": (0.1, "N m s/rad"),  # 0.1-0.5 N m at the figure eight's 1-5 rad/s
    "coulomb": (0.1, "N m"),  # half the paper disturbance's largest amplitude (0.2 N m)
}
# An RMS whose late ISE is below this fraction of the joint's whole ISE is not resolved (the difference of two
# quadratures loses it to rounding; exact-model runs of scenario 1 converge to 1e-11 rad): NaN in the table.
RMS_RESOLUTION = 1e-8
OUTPUTS = ("cost", "rms_1", "rms_2", "rms_3")  # ISE summed over joints [rad^2 s]; RMS of e1_j after 1 s [rad]
GAIN_UNITS = {  # gains class -> gain -> unit (from the classes' comments)
    "PDGains": {"kp": "N m/rad", "kd": "N m s/rad"},
    "BSPGains": {"c1": "1/s", "c2": "1/s"},
    "BSMCGains": {"mu": "1/s", "eta": "rad/s^2", "c1": "1/s", "c2": "s/rad^2", "phi": "rad/s"},
}
COLUMN_UNITS = {"cost": ("d cost", "rad^2 s", 1.0), "rms": ("d rms", "mrad", 1e3)}  # table label, unit, factor


@dataclass(frozen=True)
class Direction:
    """One row: the direction in the integrator's parameter vector along which d/ds is taken.
    Log form: the direction is the parameter's own value (d/d log x); else its reference size."""

    panel: str  # gains | plant
    name: str
    nominal: float
    unit: str
    scaling: str  # e.g. "x k", "x 0.1 kg"
    note: str
    vector: np.ndarray  # (layout.size,)


def _zero_blocks(loop: ClosedLoop) -> dict[str, np.ndarray]:
    return {n: np.zeros(k) for n, k in loop.layout.blocks}


def _direction(loop: ClosedLoop, **blocks) -> np.ndarray:
    z = _zero_blocks(loop)
    z.update(blocks)
    return loop.layout.pack(z)


def _scale(name: str, nominal: float) -> tuple[float, str]:
    """Log form (the direction is the value itself, d/d log x) where the nominal value is non-zero, else the
    reference size."""
    if nominal != 0.0:
        return nominal, f"x {'scale' if name == 'disturbance' else name}"
    size, unit = REFERENCE_SIZES[name]
    return size, f"x {size:g} {unit}"


def gain_directions(loop: ClosedLoop, gains: Gains) -> list[Direction]:
    """d/d log k for every entry of the gain vector; a scalar that is not tuned (BSMC's phi) is reported too."""
    k = gains.vector()
    names = [(g, f"{g}_{j + 1}") for g in gains.diagonal for j in range(3)] + [(g, g) for g in gains.scalars]
    units = GAIN_UNITS.get(type(gains).__name__, {})
    rows = []
    for i, (gain, name) in enumerate(names):
        e = np.zeros(k.size)
        e[i] = k[i]
        note = "not tuned (tuning/space.py)" if gain in gains.scalars else ""
        rows.append(Direction("gains", name, float(k[i]), units.get(gain, ""), "x k", note, _direction(loop, gains=e)))
    return rows


def phys_derivatives(loop: ClosedLoop, scenario: Scenario) -> dict[str, np.ndarray]:
    """d phys / d x (3,) at the scenario's drive for x = m_load [kg], m1 [kg], m2 [kg], I_ly [kg m^2], from the
    plant's own phys_vector (affine in each, so a unit step is exact): the plant only, never the law's model."""
    P, dr = loop.plant.params, scenario.drive
    base = dict(m_load=P.m_load + dr.m_load, m1=dr.mismatch_m1, m_b=dr.mismatch_m_b, I_ly=dr.mismatch_I_ly)
    phys0 = loop.plant.phys_vector(**base)

    def step(key: str) -> np.ndarray:
        return loop.plant.phys_vector(**{**base, key: base[key] + 1.0}) - phys0

    # per factor -> per kg: m1 = f P.m1; m_b = f P.m2 / 2 (the forearm pair, lumped at B_i and E_i); I_ly = f P.I_ly
    return {"m_load": step("m_load"), "m1": step("m1") / P.m1, "m2": step("m_b") / P.m2,
            "I_ly": step("I_ly") / float(P.I_ly)}


def plant_nominals(loop: ClosedLoop, scenario: Scenario) -> dict[str, float]:
    P, dr = loop.plant.params, scenario.drive
    return {"m_load": P.m_load + dr.m_load, "m1": P.m1 * dr.mismatch_m1, "m2": P.m2 * dr.mismatch_m_b,
            "I_ly": float(P.I_ly) * dr.mismatch_I_ly, "disturbance": scenario.disturbance.scale
            if scenario.disturbance.kind == "paper" else 0.0,
            # a shared coefficient: the drive's, else the plant's joints' mean
            "viscous": float(np.mean(P.viscous)) if dr.viscous is None else dr.viscous,
            "coulomb": float(np.mean(P.coulomb)) if dr.coulomb is None else dr.coulomb}


def plant_directions(loop: ClosedLoop, scenario: Scenario) -> list[Direction]:
    """Payload, m1, m2, I_ly (through the plant's phys block), the paper disturbance's scale and the joint
    friction (one value shared by the three joints: the direction moves all three, the total derivative)."""
    if scenario.disturbance.kind not in ("paper", "none"):
        raise InputError(f"disturbance: the scale derivative is that of the paper profile, got "
                         f"{scenario.disturbance.kind!r}")
    dphys, nom = phys_derivatives(loop, scenario), plant_nominals(loop, scenario)
    phase = scenario.disturbance.phase
    dq = DisturbanceSpec("paper", 1.0, phase=phase).vector() - DisturbanceSpec("paper", 0.0, phase=phase).vector()
    spec = {  # name -> (unit, note, block values per unit of the parameter)
        "m_load": ("kg", "payload on the platform", {"phys": dphys["m_load"]}),
        "m1": ("kg", "upper arm, gravity term (I_ly separate)", {"phys": dphys["m1"]}),
        "m2": ("kg", "forearm pair, m_b = m2/2 at B_i and E_i", {"phys": dphys["m2"]}),
        "I_ly": ("kg m^2", "arm inertia about its axis", {"phys": dphys["I_ly"]}),
        "disturbance": ("", "scale of the paper profile", {"disturbance": dq}),
        "viscous": ("N m s/rad", "all 3 joints together", {"viscous": np.ones(3)}),
        "coulomb": ("N m", "all 3 joints together, tanh-smoothed", {"coulomb": np.ones(3)}),
    }
    rows = []
    for name, (unit, note, blocks) in spec.items():
        size, scaling = _scale(name, nom[name])
        vec = _direction(loop, **{b: size * np.asarray(v, float) for b, v in blocks.items()})
        label = "disturbance scale" if name == "disturbance" else name
        rows.append(Direction("plant", label, nom[name], unit, scaling, note, vec))
    return rows


def _check_scenario(number: int) -> None:
    if number not in SMOOTH_SCENARIOS:
        raise InputError(f"--scenario: {number} is not supported: scenarios 3 and 4 are sampled with a one-sample "
                         "delay, quantised and noisy, so their gradients are meaningless; use 1 or 2")


class Sensitivity:
    """One controller, gain set and scenario: the outputs (cost, RMS per joint) as a CasADi function of the
    parameter vector p, with x0 fixed, and their derivatives along each Direction."""

    def __init__(self, controller: str, gains: Gains | None = None, scenario: int = 2,
                 trajectory: str = DEFAULT_TRAJECTORY, start: str = "home", duration: float = 10.0,
                 options: IntegratorOptions = OPTIONS,
                 fd_options: IntegratorOptions = FD_OPTIONS, params: DeltaParams | None = None) -> None:
        get_controller(controller)
        _check_scenario(scenario)
        if start not in START_POSES:
            raise InputError(f"--start: unknown {start!r}, expected one of {', '.join(START_POSES)}")
        if not (math.isfinite(duration) and duration > SETTLE_AFTER and float(duration).is_integer()):
            raise InputError(f"--duration: expected a whole number of seconds > {SETTLE_AFTER:g}, got {duration!r}")
        t0 = time.perf_counter()
        self.controller, self.duration, self.start = controller, float(duration), start
        self.scenario = get_scenario(scenario)
        self.loop = ClosedLoop(controller, LoopSettings(formulation="ode", trajectory=trajectory, options=options),
                               params=params)
        self.fd_loop = ClosedLoop(controller, LoopSettings(formulation="ode", trajectory=trajectory,
                                                           options=fd_options),
                                  params=params)  # same graph: a JIT cache hit
        self.loop.reference.check_reachable(self.loop.plant, self.duration)
        self.gains = gains if gains is not None else self.loop.gains_cls()
        self.p0 = self.loop.parameters(self.gains, self.scenario)
        self.x0 = self.loop.initial_state(start, self.p0)[0]  # ode: the pose only, no phys dependence
        # the public uniform grid at 1 s steps: column 0 is t = SETTLE_AFTER = 1 s, the last one the horizon
        p = ca.MX.sym("p", self.loop.layout.size)
        in_scratch(self._build, p, prefix="delta-sens-")  # the derivative integrators are JIT-compiled as built
        self.directions = gain_directions(self.loop, self.gains) + plant_directions(self.loop, self.scenario)
        self.D = np.column_stack([d.vector for d in self.directions])  # (np, rows)
        self.times = {"build": time.perf_counter() - t0}

    def _build(self, p: ca.MX) -> None:
        y = self._integrals(self.loop.integrator(self.duration, SETTLE_AFTER)(x0=self.x0, p=p)["qf"])
        self._dy = ca.Function("dy", [p], [y, ca.jacobian(y[:4], p)])
        self._y = ca.Function("y", [p], [y])
        y_fd = self._integrals(self.fd_loop.integrator(self.duration, SETTLE_AFTER)(x0=self.x0, p=p)["qf"])
        self._y_fd = ca.Function("y_fd", [p], [y_fd])

    @staticmethod
    def _integrals(qf: ca.MX) -> ca.MX:
        """[cost, late_1..3, ise_1..3]: the ISE summed over joints on [0, T], each joint's over [1 s, T], and over
        [0, T]. The gradient is taken of the integrals (AD of late_j seeds the quadrature's adjoint with 1 on
        [1 s, T] only: no cancellation), and carried to the RMS outside, where sqrt has no derivative at 0."""
        i = QUAD_NAMES.index("ise")
        ise_T, ise_1 = qf[3 * i : 3 * i + 3, -1], qf[3 * i : 3 * i + 3, 0]
        return ca.vertcat(ca.sum1(ise_T), ise_T - ise_1, ise_T)

    def _rms(self, y: np.ndarray) -> np.ndarray:
        """rms_j = sqrt(late_j / (T - 1 s)) [rad]: the requirement metric `rms` as an integral (the tuner reads
        it on its 1 ms grid; the two agree to the grid's error). NaN below RMS_RESOLUTION."""
        late, ise = y[1:4], y[4:7]
        ok = late > RMS_RESOLUTION * ise
        return np.where(ok, np.sqrt(np.maximum(late, 0.0) / (self.duration - SETTLE_AFTER)), np.nan)

    def _call(self, fn: ca.Function, p: np.ndarray):
        try:
            out = in_scratch(fn, p, prefix="delta-sens-")
        except RuntimeError as exc:
            msg = str(exc).strip().splitlines()[-1]
            raise SimulationError(f"{self.controller} in scenario {self.scenario.number}: integrator failed "
                                  f"({msg})") from None
        return out

    def values(self, p: np.ndarray | None = None, tight: bool = False) -> np.ndarray:
        """(cost [rad^2 s], rms_1..3 [rad]) at p (default: the nominal one); tight: at the FD tolerance."""
        y = self._integrals_at(p, tight)
        return np.r_[y[0], self._rms(y)]

    def _integrals_at(self, p: np.ndarray | None, tight: bool) -> np.ndarray:
        return np.asarray(self._call(self._y_fd if tight else self._y, self.p0 if p is None else p)).ravel()

    def ad(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nominal outputs (cost, rms_1..3), their derivatives along every direction (4, rows) by AD (adjoint
        CVODES), and those of the late ISE_j (3, rows) that the RMS ones are made of; an unresolved RMS (NaN) has
        NaN derivatives."""
        t0 = time.perf_counter()
        y, J = self._call(self._dy, self.p0)
        y = np.asarray(y).ravel()
        dy = np.asarray(J) @ self.D  # d cost, d late_j
        rms = self._rms(y)
        d_late = dy[1:].copy()
        dy[1:] = d_late / (2.0 * (self.duration - SETTLE_AFTER) * rms[:, None])  # d sqrt(l / T') = dl / (2 T' rms)
        self.times["ad"] = time.perf_counter() - t0
        return np.r_[y[0], rms], dy, d_late

    def fd(self, step: float = FD_STEP) -> tuple[np.ndarray, np.ndarray]:
        """Central differences along every direction with a relative step, (y(p + h v) - y(p - h v)) / 2h, at the
        FD tolerance: of the outputs (4, rows) and of the late ISE_j (3, rows)."""
        if not (math.isfinite(step) and 0 < step < 0.1):
            raise InputError(f"--fd-step: expected a relative step in (0, 0.1), got {step!r}")
        t0 = time.perf_counter()
        out, late = np.empty((len(OUTPUTS), self.D.shape[1])), np.empty((3, self.D.shape[1]))
        for j in range(self.D.shape[1]):
            v = step * self.D[:, j]
            hi, lo = self._integrals_at(self.p0 + v, True), self._integrals_at(self.p0 - v, True)
            out[:, j] = (np.r_[hi[0], self._rms(hi)] - np.r_[lo[0], self._rms(lo)]) / (2 * step)
            late[:, j] = (hi[1:4] - lo[1:4]) / (2 * step)
        self.times["fd"] = time.perf_counter() - t0
        return out, late


def agreement(ad: np.ndarray, fd: np.ndarray, panels: np.ndarray, tol: float = TOLERANCE) -> tuple[np.ndarray, ...]:
    """Per entry of (outputs, rows): the relative difference |AD - FD| / max(|AD|, |FD|), the difference over
    the largest |AD| of the same output and panel, and whether it passes (either one within tol). An entry
    that is NaN on either side (an unresolved RMS) is not checked: NaN differences, and it passes."""
    checked = np.isfinite(ad) & np.isfinite(fd)
    a, f = np.where(checked, ad, 0.0), np.where(checked, fd, 0.0)
    diff = np.abs(a - f)
    den = np.maximum(np.abs(a), np.abs(f))
    rel = np.divide(diff, den, out=np.zeros_like(diff), where=den > 0)
    scale = np.zeros_like(diff)
    for panel in np.unique(panels):
        m = panels == panel
        scale[:, m] = np.max(np.abs(a[:, m]), axis=1, keepdims=True)
    of_max = np.divide(diff, scale, out=np.zeros_like(diff), where=scale > 0)
    ok = ~checked | (rel <= tol) | (of_max <= tol)
    return np.where(checked, rel, np.nan), np.where(checked, of_max, np.nan), ok


def _worst(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.max(v)) if v.size else math.nan


def sensitivity_table(s: Sensitivity, step: float = FD_STEP) -> tuple[pd.DataFrame, np.ndarray]:
    """The table (one row per direction, each panel sorted by |d cost|) and the nominal outputs.

    The RMS check: AD against FD of the RMS itself. Where the two differ but the late ISE (smooth: RMS^2 x
    (T - 1 s)) agrees, the RMS is curved at the step: it sits near zero (scenario 1's exact model) and grows like
    the absolute value of a mismatch, so that its derivative holds over a range far below the FD step. Such an
    entry is marked `curved` in the rms check, not a disagreement."""
    y0, ad, ad_late = s.ad()
    fd, fd_late = s.fd(step)
    panels = np.array([d.panel for d in s.directions])
    rel, of_max, ok = agreement(ad, fd, panels)
    ok_late = agreement(ad_late, fd_late, panels)[2]
    rows = []
    for j, d in enumerate(s.directions):
        row = {"panel": d.panel, "parameter": d.name, "nominal": d.nominal, "unit": d.unit, "scaling": d.scaling}
        label, unit, f = COLUMN_UNITS["cost"]
        row.update({f"{label} AD [{unit}]": f * ad[0, j], f"{label} FD [{unit}]": f * fd[0, j],
                    "cost rel diff": rel[0, j], "cost diff / panel max": of_max[0, j]})
        label, unit, f = COLUMN_UNITS["rms"]
        for i in (1, 2, 3):
            row.update({f"{label}_{i} AD [{unit}]": f * ad[i, j], f"{label}_{i} FD [{unit}]": f * fd[i, j]})
        curved = [f"rms_{i}" for i in (1, 2, 3) if not ok[i, j] and ok_late[i - 1, j]]
        failed = [f"rms_{i}" for i in (1, 2, 3) if not ok[i, j] and not ok_late[i - 1, j]]
        check = ("fails: " + " ".join(failed) if failed else "") + ("; " if failed and curved else "") + (
            "curved: " + " ".join(curved) if curved else "")
        row.update({"rms rel diff (worst joint)": _worst(rel[1:, j]),
                    "rms diff / panel max (worst joint)": _worst(of_max[1:, j]), "rms check": check or "ok",
                    "agrees": bool(ok[0, j] and not failed), "note": d.note})
        rows.append(row)
    df = pd.DataFrame(rows)
    key = df[f"{COLUMN_UNITS['cost'][0]} AD [{COLUMN_UNITS['cost'][1]}]"].abs()
    order = sorted(range(len(df)), key=lambda r: (df["panel"][r] != "gains", -key[r]))
    return df.iloc[order].reset_index(drop=True), y0


def plot(df: pd.DataFrame, path, title: str) -> Path:
    """Two panels, gains and plant, horizontal bars of d cost (AD) sorted by magnitude, FD as dots."""
    from .plots import plt, save

    ad_col, fd_col = "d cost AD [rad^2 s]", "d cost FD [rad^2 s]"
    panels = [p for p in ("gains", "plant") if (df["panel"] == p).any()]
    n = [int((df["panel"] == p).sum()) for p in panels]
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 0.35 * max(n) + 2.0), squeeze=False)
    for ax, panel in zip(axes[0], panels):
        g = df[df["panel"] == panel].copy()
        g = g.iloc[np.argsort(g[ad_col].abs().to_numpy())]  # smallest at the bottom: largest on top
        labels = [f"{r.parameter} ({r.scaling})" for r in g.itertuples()]
        y = np.arange(len(g))
        ax.barh(y, g[ad_col], color=np.where(g[ad_col] > 0, "tab:red", "tab:blue"), label="AD")
        ax.plot(g[fd_col], y, "k.", ms=5, label="central FD")
        ax.axvline(0.0, color="k", lw=0.6)
        ax.set_yticks(y, labels, fontsize=8)
        what = "d cost / d log k" if panel == "gains" else "d cost / d log x, or x reference size"
        ax.set(title=f"{panel}: {what}", xlabel="d ISE [rad^2 s] (red: the cost rises, blue: it falls)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.sensitivity", description=__doc__.splitlines()[0])
    controller_arg(ap, default=None, help_="control law (default: the one in --gains, else bsmc)")
    ap.add_argument("--gains", help="gains YAML (default: the controller's default gains)")
    ap.add_argument("--scenario", type=parse_scenario, default=2, metavar="N",
                    help="1 nominal or 2 disturbed (3 and 4 are refused)")
    add_trajectory_options(ap, None, replay=True)
    ap.add_argument("--params", default=None, metavar="FILE.yaml",
                    help="the plant, also the law's model (a DeltaParams YAML with its joint friction; default: the "
                         "--gains YAML's model, else the paper's)")
    ap.add_argument("--start", default=None, choices=START_POSES,
                    help="start pose (default: the gains YAML's recorded start, else home)")
    ap.add_argument("--duration", type=float, default=10.0, metavar="S", help="horizon [s], whole seconds")
    ap.add_argument("--fd-step", type=float, default=FD_STEP, metavar="H",
                    help="relative step of the central differences")
    ap.add_argument("--out", default="runs/sensitivity", help="output folder")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    _check_scenario(a.scenario)
    gains, label, gf = None, "default gains", None
    if a.gains:
        gf = load_gains(a.gains, controller=a.controller)  # an explicit --controller must match the file
        a.controller, gains, label = gf.controller, gf.gains, Path(a.gains).stem
    replay_path(a, gf, a.gains)
    a.controller = a.controller or "bsmc"
    if not (math.isfinite(a.fd_step) and 0 < a.fd_step < 0.1):
        raise InputError(f"--fd-step: expected a relative step in (0, 0.1), got {a.fd_step!r}")
    check_output_dir(a.out, "--out")
    params = DeltaParams.from_yaml(a.params) if a.params else gf.model if gf is not None else None
    s = Sensitivity(a.controller, gains, a.scenario, a.trajectory, a.start, a.duration, params=params)
    df, y0 = sensitivity_table(s, a.fd_step)
    wall = time.perf_counter() - t0
    head = (f"{a.controller} ({label}), scenario {a.scenario}, {a.trajectory} from {a.start}, {a.duration:g} s; "
            f"cost (ISE) {y0[0]:.6g} rad^2 s, RMS after 1 s {', '.join(f'{1e3 * v:.4g}' for v in y0[1:])} mrad")
    refs = ", ".join(f"{k} {v:g} {u}" for k, (v, u) in REFERENCE_SIZES.items())
    how = (f"ode plant (CVODES), AD at reltol {OPTIONS.reltol:g}, central FD (relative step {a.fd_step:g}) at "
           f"{FD_OPTIONS.reltol:g}; log form d y / d log x = x dy/dx, or d y / d x x reference size where x is "
           f"zero ({refs}); only the plant is perturbed")
    print(f"{head}\n{how}")
    shown = [c for c in df.columns if not (c.startswith("d rms_") and " FD " in c) and "rel diff" not in c
             and c != "note"]
    print(format_table(df[shown], nan="nan"))
    bad = df[~df["agrees"]]
    print("FD check: " + (f"every row agrees with AD to {TOLERANCE:g} (relative, or of the panel's largest entry)"
                           if bad.empty else f"{len(bad)} rows disagree: {', '.join(bad['parameter'])}"))
    unresolved = [f"rms_{i}" for i, v in enumerate(y0[1:], 1) if not np.isfinite(v)]
    curved = df[df["rms check"].str.contains("curved")]
    if not curved.empty:
        print(f"RMS curved at the step (near zero; the late ISE agrees): {', '.join(curved['parameter'])}")
    if unresolved:
        print(f"not resolved (late ISE below {RMS_RESOLUTION:g} of the joint's ISE): {', '.join(unresolved)}, NaN")
    out = Path(a.out)
    stem = f"{a.controller}-s{a.scenario}-{label.replace(' ', '_')}"
    write_text_atomic(out / f"{stem}.csv", df.to_csv(index=False, float_format="%.10g"))
    write_text_atomic(out / f"{stem}.md", f"{head}\n\n{how}\n\n" + to_markdown(df, nan="nan"))
    png = plot(df, out / f"{stem}.png", f"{a.controller} ({label}), scenario {a.scenario}: ISE sensitivities")
    print(f"wrote {out / f'{stem}.csv'}\nwrote {out / f'{stem}.md'}\nwrote {png}")
    t = s.times
    print(f"wall time {time.perf_counter() - t0:.2f} s (build {t['build']:.2f} s, AD {t['ad']:.2f} s, "
          f"FD {t['fd']:.2f} s over {2 * len(df)} runs; table {wall:.2f} s)")
    return 0 if bad.empty else 1


if __name__ == "__main__":
    sys.exit(run_cli(main))
