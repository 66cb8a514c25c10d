"""Joint-torque disturbances d_a(t) (N m), unknown to every controller (docs/conventions.md).

All shapes are one parametric CasADi expression, so switching between none, the
paper's profile and a random draw changes parameters, never the graph:

    d(t) = s_paper * paper(t; phase) + sum_k a_jk sin(w_jk t + phi_jk)

The phase (3,) rad shifts the sinusoids of the paper's profile (robustness draws).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import InputError

N_MODES = 6  # sinusoids per joint in the random disturbance
RANDOM_BAND = (0.5, 10.0)  # rad/s, band of the random disturbance
RANDOM_RMS = 0.1  # N m, RMS per joint of the random disturbance at scale 1
OFF = 4  # q = [scale, phase (3), amplitudes, frequencies, phases of the random modes]
N_PARAMS = OFF + 3 * 3 * N_MODES


def paper_disturbance(t: ca.SX, phase=(0.0, 0.0, 0.0)) -> ca.SX:
    """The project's reconstruction of the paper's Fig. 4 (docs/conventions.md).

    Parameters
    ----------
    t : casadi.SX
        Time, s.
    phase : sequence of 3, optional
        Phase shifts of the three sinusoids, rad.

    Returns
    -------
    casadi.SX
        d (3,), N m.
    """
    step = ca.if_else(t >= 2.0, 1.0, 0.0)
    return ca.vertcat(0.2 * ca.sin(5 * t + phase[0]) + 0.1 * step, 0.15 * ca.cos(3 * t + phase[1]),
                      0.1 * ca.sin(7 * t + 1 + phase[2]))


def disturbance_expr(t: ca.SX, q: ca.SX) -> ca.SX:
    """The parametric disturbance d(t) of the module docstring.

    Parameters
    ----------
    t : casadi.SX
        Time, s.
    q : casadi.SX
        Parameters (N_PARAMS,), laid out as `DisturbanceSpec.vector`.

    Returns
    -------
    casadi.SX
        d (3,), N m.
    """
    n = 3 * N_MODES
    amp = ca.reshape(q[OFF : OFF + n], 3, N_MODES)
    w = ca.reshape(q[OFF + n : OFF + 2 * n], 3, N_MODES)
    ph = ca.reshape(q[OFF + 2 * n : OFF + 3 * n], 3, N_MODES)
    rand = ca.sum2(amp * ca.sin(w * t + ph))
    return q[0] * paper_disturbance(t, (q[1], q[2], q[3])) + rand


DISTURBANCE_KINDS = ("none", "paper", "random")


@dataclass(frozen=True)
class DisturbanceSpec:
    """Which disturbance a run gets, as the numbers of `disturbance_expr`.

    Parameters
    ----------
    kind : {"none", "paper", "random"}, optional
        The profile.
    scale : float, optional
        Factor on the amplitude, >= 0.
    seed : int, optional
        Seed of the random profile.
    phase : tuple of 3 float, optional
        Shifts of the paper profile's sinusoids, rad.

    Raises
    ------
    InputError
        If the kind is unknown or the scale is negative or not finite.
    """

    kind: str = "none"
    scale: float = 1.0
    seed: int = 0
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in DISTURBANCE_KINDS:
            raise InputError(f"disturbance: unknown {self.kind!r}, expected one of {', '.join(DISTURBANCE_KINDS)}")
        if not (np.isfinite(self.scale) and self.scale >= 0.0):
            raise InputError(f"disturbance scale: expected a finite number >= 0, got {self.scale!r}")

    def vector(self) -> np.ndarray:
        """The parameter vector q of `disturbance_expr`.

        Returns
        -------
        numpy.ndarray
            (N_PARAMS,): scale, phase (3,) rad, then the random modes' amplitudes N m, frequencies rad/s and
            phases rad (3 x N_MODES each, column-major); zeros for kind none.
        """
        q = np.zeros(N_PARAMS)
        n = 3 * N_MODES
        if self.kind == "paper":
            q[0] = self.scale
            q[1:4] = self.phase
        elif self.kind == "random":
            rng = np.random.default_rng(self.seed)
            amp = rng.standard_normal((3, N_MODES))
            # RMS of sum a_k sin(.) is sqrt(sum a_k^2 / 2).
            amp *= self.scale * RANDOM_RMS / np.sqrt(0.5 * np.sum(amp**2, axis=1, keepdims=True))
            w = rng.uniform(*RANDOM_BAND, size=(3, N_MODES))
            ph = rng.uniform(0.0, 2 * np.pi, size=(3, N_MODES))
            # column-major, as ca.reshape reads it
            q[OFF : OFF + n] = amp.ravel(order="F")
            q[OFF + n : OFF + 2 * n] = w.ravel(order="F")
            q[OFF + 2 * n :] = ph.ravel(order="F")
        return q


_t = ca.SX.sym("t")
_q = ca.SX.sym("q", N_PARAMS)
disturbance = ca.Function("disturbance", [_t, _q], [disturbance_expr(_t, _q)], ["t", "q"], ["d"])
