"""Matplotlib figures (Agg backend, PNG)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from controllers.results import SimResult  # noqa: E402
from model.params import new_file_mode


def save(fig, path: str | os.PathLike[str]) -> Path:
    """Write a PNG atomically and close the figure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.chmod(tmp, new_file_mode())  # mkstemp makes it 0600
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def plot_run(res: SimResult, path: str | os.PathLike[str]) -> Path:
    """Cartesian path against the reference, joint errors, torques."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    ax.plot(res.p_ref[:, 0], res.p_ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(res.p[:, 0], res.p[:, 1], lw=1.2, label=res.meta["controller"])
    ax.set(xlabel="x [m]", ylabel="y [m]", title="platform path (top view)", aspect="equal")
    ax.legend()
    ax = axes[1]
    for j in range(3):
        ax.plot(res.t, 1e3 * res.err[:, j], lw=1, label=f"joint {j + 1}")
    ax.set(xlabel="t [s]", ylabel="e1 [mrad]", title="joint errors", yscale="symlog")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.legend()
    ax = axes[2]
    for j in range(3):
        ax.plot(res.t, res.tau[:, j], lw=1, label=f"joint {j + 1}")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set(xlabel="t [s]", ylabel="tau [N m] (symlog)", title="joint torques")
    ax.legend()
    fig.suptitle(f"{res.meta['controller']}, scenario {res.meta['scenario']}, start {res.meta['start']}")
    fig.tight_layout()
    return save(fig, path)


def overlay_errors(runs: Sequence[tuple[str, SimResult]], path, title: str = "joint errors") -> Path:
    """e1 of several runs, one panel per joint."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for label, res in runs:
        for j in range(3):
            axes[j].plot(res.t, 1e3 * res.err[:, j], lw=1, label=label)
    for j in range(3):
        axes[j].set_yscale("symlog", linthresh=1.0)
        axes[j].set_ylabel(f"e1 joint {j + 1} [mrad]")
        axes[j].grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def plot_path_xz(runs: Sequence[tuple[str, SimResult]], path: str | os.PathLike[str], title: str = "",
                 zoom: float | None = 2e-3) -> Path:
    """The platform path in the x-z plane: the reference and each run's tracked path (left), and each run's
    distance to the reference against time (right, mm); `zoom` m: the inset's half-width around the place point
    of a pick cycle (None: no inset)."""
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1.4, 1]})
    ref = runs[0][1]
    ax.plot(1e3 * ref.p_ref[:, 0], 1e3 * ref.p_ref[:, 2], "k--", lw=1, label="reference", zorder=3)
    for k, (label, r) in enumerate(runs):
        ax.plot(1e3 * r.p[:, 0], 1e3 * r.p[:, 2], lw=1, label=label, zorder=4 - k)
        ax2.semilogy(r.t, np.maximum(1e3 * np.linalg.norm(r.p - r.p_ref, axis=1), 1e-6), lw=0.8, label=label)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.legend(loc="lower left", fontsize=8)
    ax2.axhline(0.1, color="grey", lw=0.8, ls=":", label="0.1 mm")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("|p - p_ref| [mm]")
    ax2.legend(loc="best", fontsize=8)
    traj = ref.meta.get("trajectory")
    place = getattr(traj, "place_point", None)
    if zoom and place is not None:
        lo, hi = np.min(ref.p_ref[:, 2]), np.max(ref.p_ref[:, 2])
        ax.set_ylim(1e3 * (lo - 1.2 * (hi - lo)), 1e3 * (hi + 0.3 * (hi - lo)))  # room below for the inset
        ins = ax.inset_axes([0.38, 0.05, 0.3, 0.5])
        ins.plot(1e3 * ref.p_ref[:, 0], 1e3 * ref.p_ref[:, 2], "k--", lw=1, zorder=3)
        for k, (_, r) in enumerate(runs):
            ins.plot(1e3 * r.p[:, 0], 1e3 * r.p[:, 2], lw=1, zorder=4 - k)
        ins.set_xlim(1e3 * (place[0] - zoom), 1e3 * (place[0] + zoom))
        ins.set_ylim(1e3 * (place[2] - zoom), 1e3 * (place[2] + zoom))
        ins.set_title(f"place point, +-{1e3 * zoom:g} mm", fontsize=7)
        ins.tick_params(labelsize=6)
    fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)
