"""The nominal Lyapunov derivative V2' of the BSMC laws (docs/controllers.md), in numpy.

With the nominal model the closed loop gives S2' exactly, so V2' is a function
of the errors alone:

  eq. (36):  V2' = -e1'c1e1 + e1'e2 - |S2|^2 (e1'e2 + e2'c2e2) - S2' eta sat(S2/phi)
  variant:   V2' = -e1'(c1 + mu)e1 - S2'c2S2 - S2' eta sat(S2/phi)

Arrays: e1, e2 (..., 3) rad, rad/s; gains as BSMCGains.
"""

from __future__ import annotations

import numpy as np

from model.errors import InputError

from .bsmc import BSMCGains


def _sat(x: np.ndarray) -> np.ndarray:
    return np.clip(x, -1.0, 1.0)


def v2dot(law: str, e1: np.ndarray, e2: np.ndarray, g: BSMCGains) -> np.ndarray:
    """The nominal V2' of a BSMC law at given errors (the formulas of the module docstring).

    Parameters
    ----------
    law : {"bsmc", "bsmc-lyap"}
        Eq. (36) or the Lyapunov-consistent variant.
    e1 : numpy.ndarray
        Joint error (..., 3), rad.
    e2 : numpy.ndarray
        Velocity error (..., 3), rad/s.
    g : BSMCGains
        The gains.

    Returns
    -------
    numpy.ndarray
        V2' (...), one value per error point. V2 adds e1 [rad] and S2 [rad/s] terms, as the paper does,
        so V2' has no single unit.

    Raises
    ------
    InputError
        If `law` is neither of the two.
    """
    mu, eta, c1, c2 = (np.asarray(getattr(g, n)) for n in ("mu", "eta", "c1", "c2"))
    S2 = mu * e1 + e2
    sliding = np.sum(S2 * eta * _sat(S2 / g.phi), axis=-1)
    if law == "bsmc":
        cross = np.sum(e1 * e2, axis=-1)
        return (-np.sum(c1 * e1**2, axis=-1) + cross
                - np.sum(S2**2, axis=-1) * (cross + np.sum(c2 * e2**2, axis=-1)) - sliding)
    if law == "bsmc-lyap":
        return -np.sum((c1 + mu) * e1**2, axis=-1) - np.sum(c2 * S2**2, axis=-1) - sliding
    raise InputError(f"law: expected bsmc or bsmc-lyap, got {law!r}")


def errors_along(res, reference, g: BSMCGains) -> tuple[np.ndarray, np.ndarray]:
    """The errors of a run on its grid: e1 = theta - theta_d, e2 = theta' - alpha1, alpha1 = -c1 e1 + theta_d'.

    Parameters
    ----------
    res : SimResult
        A closed-loop run with dense output.
    reference : Reference
        The reference the run followed.
    g : BSMCGains
        The gains (c1 is read).

    Returns
    -------
    e1 : numpy.ndarray
        (N, 3), rad.
    e2 : numpy.ndarray
        (N, 3), rad/s.
    """
    dth_d = np.asarray(reference.joint.map(len(res.t))(res.t)[1]).T
    e1 = res.theta - res.theta_ref
    e2 = res.dtheta - (-np.asarray(g.c1) * e1 + dth_d)
    return e1, e2
