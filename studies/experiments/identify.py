"""identify: studies.identify on simulated logs of a known robot: recovery, calibration and validation."""

from __future__ import annotations

import numpy as np
import pandas as pd

from controllers import simulate
from model.params import DeltaParams
from model.scenarios import get_scenario
from model.trajectories import resolve_trajectory
from studies.experiments.common import Config
from studies.identify import NAMES, Log, LogLoop, bootstrap, fit, phys_of, torque_residual

PAPER = DeltaParams()
#: The issue's robot: a 0.3 kg payload, I_ly x 1.2, viscous 0.05 N m s/rad and Coulomb 0.1 N m per joint.
TRUTH = PAPER.replace(I_ly=1.2 * PAPER.I_ly, m_load=0.3, viscous=0.05, coulomb=0.1)


BOOTSTRAP = 10  # simulated logs per fit


def simulated_log(seed: int, trajectory: str = "figure8", truth: DeltaParams = TRUTH, duration: float = 10.0) -> Log:
    """A drive log as a real one would be: BSMC's default gains on the paper's model driving `truth`, sensed as in
    scenario 4 (2^17-count encoder, 1e-4 rad noise with this seed, 1 kHz, one-sample delay), no disturbance; the
    sensed angles and the applied torques."""
    sc = get_scenario(4, "none", noise_seed=seed, m_load=0.0)
    r = simulate("bsmc", None, sc, duration=duration, dt=1e-3, params=truth, nominal=PAPER,
                 settings=sc.settings.replace(trajectory=resolve_trajectory(trajectory)))
    return Log(f"{trajectory}, seed {seed}", r.t, r.theta_meas, r.tau)


def exp_identify(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """identify: 20 noise seeds (quick: 2) of a 10-s figure-eight log of `TRUTH`, each fitted alone with
    `--bootstrap 10` (quick: 2): per parameter the error against the truth (median and worst, %) and how often the
    printed 2-sigma interval covers the truth, with and without the bootstrap; then the fit of seed 1 on a
    held-out circle log (seed 1001): the torque residual against the truth's.

    Parameters
    ----------
    cfg : Config
        quick: 2 seeds, 2 bootstrap logs each.

    Returns
    -------
    title : str
    table : pandas.DataFrame
        One row per parameter.
    notes : list of str
        The parameters within 3 % in every seed, the coverage over all pairs, and the validation ratio.
    """
    seeds = range(1, 3 if cfg.quick else 21)
    k = 2 if cfg.quick else BOOTSTRAP
    truth = phys_of(TRUTH)
    loop = LogLoop("bsmc", None, get_scenario(4, "none", m_load=0.0), resolve_trajectory("figure8"), PAPER)
    errs, covered, fits, raw_errs, raw_cov, within1 = [], [], [], [], [], []
    for s in seeds:
        log = simulated_log(s)
        f0 = fit([log])
        f = bootstrap(f0, [log], PAPER, loop, k, seed=1000 * s)
        fits.append(f)
        errs.append((f.estimate - truth) / truth)
        covered.append(np.abs(f.estimate - truth) <= 2 * f.stderr)
        within1.append(np.abs(f.estimate - truth) <= f.stderr)
        raw_errs.append((f0.estimate - truth) / truth)
        raw_cov.append(np.abs(f0.estimate - truth) <= 2 * f0.stderr)
    errs, covered = np.array(errs), np.array(covered)
    table = pd.DataFrame({"parameter": NAMES, "truth": truth,
                          "median error [%]": 100 * np.median(errs, axis=0),
                          "worst |error| [%]": 100 * np.max(np.abs(errs), axis=0),
                          "1-sigma covers [%]": 100 * np.mean(within1, axis=0),
                          "2-sigma covers [%]": 100 * np.mean(covered, axis=0),
                          "median 1-sigma [%]": 100 * np.median([f.stderr / truth for f in fits], axis=0),
                          "no bootstrap: worst [%]": 100 * np.max(np.abs(raw_errs), axis=0),
                          "no bootstrap: covers [%]": 100 * np.mean(raw_cov, axis=0)})
    held = simulated_log(1001, "circle")
    r_fit = torque_residual(held, fits[0].estimate)
    r_true = torque_residual(held, truth)
    within = [n for n, e in zip(NAMES, np.max(np.abs(errs), axis=0)) if e <= 0.03]
    notes = [f"with --bootstrap {k}: within 3 % in all {len(seeds)} seeds: {', '.join(within) or 'none'} "
             f"({len(within)} of 9)",
             f"2-sigma coverage over the {covered.size} seed and parameter pairs: {100 * covered.mean():.1f} % "
             f"(without the bootstrap {100 * np.mean(raw_cov):.1f} %); 1-sigma {100 * np.mean(within1):.1f} % (a "
             "calibrated interval: 68 %)",
             f"held-out circle log: torque residual RMS of the fit {np.mean(r_fit):.4g} N m against the truth's "
             f"{np.mean(r_true):.4g} N m (ratio {np.mean(r_fit) / np.mean(r_true):.3f})"]
    return (f"identify: studies.identify on {len(seeds)} simulated 10-s figure-eight logs (BSMC default gains, "
            "scenario 4 sensing, no disturbance)", table, notes)
