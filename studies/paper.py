"""`python -m studies.paper --out DIR`: the paper's Figs. 4-10, convergence times, Lyapunov audit."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

from controllers import CONTROLLERS, BSMCGains
from controllers.closed_loop import shared_loop
from controllers.lyapunov import errors_along, v2dot
from model.errors import InputError
from model.params import write_text_atomic
from tuning.cli import ArgumentParser, run_cli
from tuning.paths import check_output_dir
from tuning.tables import format_table, to_markdown

from .plots import plt, save

LABELS = {name: c.label for name, c in CONTROLLERS.items()}  # each controller's own (controllers/*.py)
STYLE = {"pd": ":", "bsp": "-.", "bsmc": "-", "bsmc-lyap": "--", "ctc": (0, (1, 1)), "stsmc": (0, (5, 1, 1, 1))}
PAPER_CONVERGENCE = {  # s, as the paper states them (Sec. 4)
    "pd": ("about 0.9", "about 0.9", "about 0.9"),
    "bsp": ("about 0.3", "about 0.6", "about 0.6"),
    "bsmc": ("about 0.1", "about 0.6", "about 0.6"),
    "bsmc-lyap": ("not in the paper",) * 3,
    "ctc": ("not in the paper",) * 3,
    "stsmc": ("not in the paper",) * 3,
}


def run_all(duration: float = 10.0, dt: float = 1e-3) -> dict:
    runs = {}
    for c in CONTROLLERS:
        loop = shared_loop(c)
        for s in (1, 2):
            runs[c, s] = (loop.run(scenario=s, duration=duration, dt=dt), loop)
    return runs


def fig_disturbance(res, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for j in range(3):
        ax.plot(res.t, res.d[:, j], label=f"d{j + 1}")
    ax.set(xlabel="t [s]", ylabel="joint torque disturbance [N m]", title="Fig. 4: scenario-2 disturbance")
    ax.legend()
    ax.grid(alpha=0.3)
    return save(fig, out / "fig4_disturbance.png")


def fig_paths(runs, s: int, out: Path, num: int) -> Path:
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    ref = runs["bsmc", s][0]
    ax.plot(*ref.p_ref.T, "k", lw=2, alpha=0.4, label="reference")
    ax2.plot(ref.p_ref[:, 0], ref.p_ref[:, 1], "k", lw=2, alpha=0.4, label="reference")
    for c in CONTROLLERS:
        r = runs[c, s][0]
        ax.plot(*r.p.T, ls=STYLE[c], lw=1, label=LABELS[c])
        ax2.plot(r.p[:, 0], r.p[:, 1], ls=STYLE[c], lw=1, label=LABELS[c])
    ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax2.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="top view")
    ax2.legend(fontsize=8)
    what = "without disturbances" if s == 1 else "with unknown external disturbances"
    fig.suptitle(f"Fig. {num}: trajectory response {what}")
    return save(fig, out / f"fig{num}_trajectory_s{s}.png")


def fig_joints(runs, s: int, out: Path, num: int, errors: bool) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for j in range(3):
        ax = axes[j]
        if not errors:
            ax.plot(runs["bsmc", s][0].t, runs["bsmc", s][0].theta_ref[:, j], "k", lw=2, alpha=0.4, label="reference")
        for c in CONTROLLERS:
            r = runs[c, s][0]
            y = r.err[:, j] if errors else r.theta[:, j]
            ax.plot(r.t, y, ls=STYLE[c], lw=1, label=LABELS[c])
        if errors:
            ax.set_yscale("symlog", linthresh=1e-3)
            ax.axhspan(-2e-3, 2e-3, color="g", alpha=0.08)
        ax.set_ylabel(f"joint {j + 1} {'error' if errors else 'angle'} [rad]")
        ax.grid(alpha=0.3)
        ax.set_title(f"({'abc'[j]})", loc="left")
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("t [s]")
    what = "without disturbances" if s == 1 else "with unknown external disturbances"
    kind = "angle errors (symlog; green: the 2 mrad band)" if errors else "angle trajectory response"
    fig.suptitle(f"Fig. {num}: joint {kind} {what}")
    fig.tight_layout()
    return save(fig, out / f"fig{num}_joint_{'errors' if errors else 'angles'}_s{s}.png")


def convergence_table(runs) -> pd.DataFrame:
    rows = []
    for (c, s), (r, _) in runs.items():
        m = r.metrics()
        for j in range(3):
            rows.append({
                "controller": c, "scenario": s, "joint": j + 1,
                "convergence_time [s]": float(m["convergence_time"].iloc[j]),
                "paper": PAPER_CONVERGENCE[c][j] if s in (1, 2) else "",
                "rms_err_after_1s [mrad]": 1e3 * float(m["rms_err_after_1s"].iloc[j]),
                "max_err_after_1s [mrad]": 1e3 * float(m["max_err_after_1s"].iloc[j]),
                "tau(t=0) [N m]": float(r.tau_cmd[0, j]),
            })
    return pd.DataFrame(rows)


def lyapunov_audit(runs, out: Path) -> tuple[pd.DataFrame, list[Path]]:
    g = BSMCGains()
    rows, paths = [], []
    fig, ax = plt.subplots(figsize=(9, 4))
    for law in ("bsmc", "bsmc-lyap"):
        for s in (1, 2):
            r, loop = runs[law, s]
            e1, e2 = errors_along(r, loop.reference, g)
            v = v2dot(law, e1, e2, g)
            rows.append({"law": law, "scenario": s, "max V2' along run": float(np.max(v)),
                         "fraction of samples with V2' > 0": float(np.mean(v > 0))})
            if s == 1:
                ax.plot(r.t, -v, ls=STYLE[law], label=f"{LABELS[law]}: -V2'")
    ax.set(xscale="log", yscale="log", xlabel="t [s]", ylabel="-V2' (nominal)", title="Lyapunov audit along runs")
    ax.legend()
    paths.append(save(fig, out / "lyapunov_along_runs.png"))

    # Sweep: one joint's (e1, e2) plane, the others at zero. V2' of eq. (36) there.
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    e1g = np.linspace(-6, 6, 241)
    e2g = np.linspace(-60, 60, 241)
    E1, E2 = np.meshgrid(e1g, e2g)
    for j in range(3):
        a = np.zeros(E1.shape + (3,))
        b = np.zeros(E1.shape + (3,))
        a[..., j], b[..., j] = E1, E2
        V = v2dot("bsmc", a, b, g)
        pos = V > 0
        rr = np.where(pos, np.hypot(E1, E2 / 10.0), np.inf)
        k = np.unravel_index(np.argmin(rr), rr.shape)
        rows.append({"law": "bsmc", "scenario": f"sweep joint {j + 1}", "max V2' along run": np.nan,
                     "fraction of samples with V2' > 0": float(np.mean(pos)),
                     "nearest positive (e1, e2)": f"({E1[k]:.2f} rad, {E2[k]:.1f} rad/s)" if pos.any() else "none"})
        axes[j].contourf(E1, E2, pos, levels=[-0.5, 0.5, 1.5], colors=["#dde8f5", "#e8743b"])
        axes[j].set(xlabel=f"e1 joint {j + 1} [rad]", ylabel=f"e2 joint {j + 1} [rad/s]",
                    title=f"joint {j + 1}: orange where V2' > 0")
    fig.suptitle("Eq. (36) with the paper's gains: sign of the nominal V2' (other joints at zero error)")
    fig.tight_layout()
    paths.append(save(fig, out / "lyapunov_sweep.png"))
    # 6-D random sweep: the smallest error norm at which V2' > 0
    rng = np.random.default_rng(0)
    dirs = rng.standard_normal((20000, 6))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = np.geomspace(1e-3, 50, 200)
    first = np.inf
    for rad in radii:
        x = rad * dirs
        if np.any(v2dot("bsmc", x[:, :3], x[:, 3:], g) > 0):
            first = rad
            break
    rows.append({"law": "bsmc", "scenario": "6-D random sweep", "max V2' along run": np.nan,
                 "fraction of samples with V2' > 0": np.nan,
                 "nearest positive (e1, e2)": f"|(e1, e2)| = {first:.3g} (20000 directions)"})
    return pd.DataFrame(rows), paths


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m studies.paper", description=__doc__)
    ap.add_argument("--out", default="runs/paper", help="output folder")
    ap.add_argument("--duration", type=float, default=10.0, help="horizon [s]")
    a = ap.parse_args(argv)
    if not a.duration > 0:
        raise InputError(f"--duration: expected a positive number of seconds, got {a.duration}")
    check_output_dir(a.out, "--out")  # before the runs: they take a minute
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"simulating {len(CONTROLLERS)} controllers x 2 scenarios ...", file=sys.stderr)
    runs = run_all(a.duration)
    files = [fig_disturbance(runs["bsmc", 2][0], out)]
    for s, (ft, fe, fa) in {1: (5, 6, 7), 2: (8, 9, 10)}.items():
        files.append(fig_paths(runs, s, out, ft))
        files.append(fig_joints(runs, s, out, fe, errors=True))
        files.append(fig_joints(runs, s, out, fa, errors=False))
    conv = convergence_table(runs)
    audit, apaths = lyapunov_audit(runs, out)
    files += apaths
    md = ["# Convergence times (|e1| stays below 2 mrad), measured against the paper", "",
          "From home at rest, 10 s, default gains (README). NaN: never converges.", "",
          to_markdown(conv), "",
          "# Lyapunov audit (docs/controllers.md)", "",
          to_markdown(audit, nan="-"), ""]
    write_text_atomic(out / "convergence.md", "\n".join(md))
    files.append(out / "convergence.md")
    print(format_table(conv))
    print()
    print(format_table(audit, nan="-"))
    for f in files:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
