"""Super-twisting sliding mode on s = e1' + Lambda e1, on top of the model-based terms:

    tau = Mbar (theta_d'' - Lambda e1' + u) + Cbar theta' + gbar,
    u   = -k1 |s|^(1/2) sign(s) + v,    v' = -k2 sign(s)    (elementwise),

v (rad/s^2) being the law's own state (n_state = 3, v(0) = 0). With the plant
Mbar theta'' + Cbar theta' + gbar + d = tau and an exact model, s' = u + w with w = -Mbar^-1 d:
(s, v + w) is the super-twisting algorithm perturbed by w'.

The surface: the backstepping surface S2 = mu e1 + e2 = e1' + (c1 + mu) e1 is this same linear
surface with Lambda = c1 + mu, and only that sum would enter the closed loop; one diagonal Lambda
instead of the pair (c1, mu) leaves the tuner no redundant direction.

sign is smoothed, because the continuous loop must: with the exact sign, IDAS stops at t = 0.114 s
(too much work, and NaN Jacobians of |s|^(1/2) at s = 0) where s first reaches 0 and v' starts to
switch. sign(s) -> s / (s^2 + eps^2)^(1/2) and |s|^(1/2) sign(s) -> s / (s^2 + eps^2)^(1/4), with
eps = 0.01 rad/s (a scalar gain like BSMC's phi, not tuned): the exact terms for |s| >> eps, smooth,
and inside the layer a linear PI on s (gains k1 eps^(-1/2), k2 / eps). Once s has been reached, it
stays inside (|s| < 7e-4 rad/s after 1 s in scenario 2), so there the law works as that PI; the
price is |s| = O(eps) instead of 0 (eps = 1e-3 divides the scenario-2 RMS errors by 6 to 9 but makes
the DAE loops slow: 681 000 IDAS steps from the reference start). The sampled loop uses the same
law; a gains file may set eps as small as wanted there (1e-9: practically the exact sign).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import casadi as ca

from .base import Controller, Gains


@dataclass(frozen=True)
class STSMCGains(Gains):
    """Not in the paper.

    Stability (scenario 2): s' = -k1 |s|^(1/2) sign(s) + z, z' = -k2 sign(s) + rho with z = v + w,
    rho = w' = -d/dt (Mbar^-1 d). Without the step, d' is bounded (|d1'| <= 1, |d2'| <= 0.45,
    |d3'| <= 0.7 N m/s), and max |rho| = (11.7, 6.9, 8.9) rad/s^3 along the figure-eight,
    (13.6, 7.0, 8.9) along the run from home; L = 15 rad/s^3 on every joint.
    Levant's sufficient condition (k2 > L, k1^2 >= 4 L (k2 + L) / (k2 - L)) asks, with k2 = 200,
    k1 >= 8.4; Moreno-Osorio's quadratic-Lyapunov condition without a state-dependent term
    (k1 > 0, k2 > 3 L + 2 L^2 / k1^2) asks k2 > 46.1 with k1 = 20. Both hold on every joint
    (for the exact sign; with eps > 0 they give |s| = O(eps) instead of s = 0).

    The step of d1 at 2 s has no bounded derivative: it moves z by Mbar^-1 (0.1, 0, 0) N m, about
    (0.94, 0.24, 0.30) rad/s^2, i.e. it restarts the algorithm from a new initial condition, from
    which it converges in finite time again (the conditions give global finite-time stability, not
    only near s = 0). k2 = 200 rad/s^3, 13 times L, lets v take up the jump within about 20 ms:
    |s| rises to at most 6.7e-4 rad/s, and e1 does not show it (max |e1| over [1.9, 2.5] s: 6.7, 13,
    29 µrad per joint, as over [1.5, 1.9] s: 5.7, 29, 30 µrad, the smoothing's error).

    Lambda and k1 were picked on scenario 1 from home, where the s-dynamics are exactly the scalar
    super-twisting algorithm per joint (simulated at 2 µs steps over a small grid), for the paper's
    BSMC convergence times (|e1| < 2 mrad to the end after about 0.1 s on joint 1, 0.6 s on joints
    2 and 3); the closed loop measures 0.116, 0.548, 0.603 s, with tau_cmd(0) = (-129, 25, 30) N m.
    """

    diagonal: ClassVar[tuple[str, ...]] = ("lam", "k1", "k2")
    scalars: ClassVar[tuple[str, ...]] = ("eps",)
    lam: tuple[float, float, float] = (60.0, 10.0, 10.0)  # the surface s = e1' + lam e1
    k1: tuple[float, float, float] = (200.0, 20.0, 20.0)
    k2: tuple[float, float, float] = (200.0, 200.0, 200.0)
    eps: float = 1e-2  # width of the smoothed sign (not tuned)


def sliding_variable(s, k):
    return s["de1"] + k["lam"] * s["e1"]


def smooth_sign(x, eps):
    """x / (x^2 + eps^2)^(1/2): sign(x) for |x| >> eps, smooth, slope 1/eps at 0."""
    return x / ca.sqrt(x * x + eps * eps)


def smooth_sqrt_sign(x, eps):
    """x / (x^2 + eps^2)^(1/4): |x|^(1/2) sign(x) for |x| >> eps, smooth, slope eps^(-1/2) at 0."""
    return x / ca.sqrt(ca.sqrt(x * x + eps * eps))


class STSMC(Controller, register=True):
    name = "stsmc"
    gains_cls = STSMCGains
    description = "super-twisting sliding mode on s = e1' + Lambda e1"
    label = "Super-twisting SMC"
    # k2 from 20 rad/s^3: above the scenario-2 bound L = 15 of the perturbation's rate (STSMCGains)
    search_space = {"lam": (0.5, 300.0), "k1": (1.0, 1e3), "k2": (20.0, 1e4)}
    # s in rad/s; u = -k1 |s|^(1/2) sign(s) + v in rad/s^2 (inside Mbar), v' = -k2 sign(s)
    units = {"lam": "1/s", "k1": "(rad/s)^(1/2)/s", "k2": "rad/s^3", "eps": "rad/s"}
    n_state = 3  # v, the super-twisting integral (rad/s^2)

    def torque(self, s, k):
        sv = sliding_variable(s, k)
        u = -k["k1"] * smooth_sqrt_sign(sv, k["eps"]) + s["xc"]
        return s["Mbar"] @ (s["ddtheta_d"] - k["lam"] * s["de1"] + u - s["F"])

    def state_rhs(self, s, k):
        return -k["k2"] * smooth_sign(sliding_variable(s, k), k["eps"])
