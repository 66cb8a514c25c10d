"""`JointwiseSampler`: a TPE per joint, on that joint's own share of the cost and its own requirements.

Every law here is tuned joint by joint: each gain has one entry per joint (`<gain>_<joint>`),
and a joint's tracking error depends on the other joints' gains only through the
coupling of the dynamics, which the model-based laws largely cancel (its torque peak
does not: `python -m studies.experiments coupling`, docs/tuning.md). One simulation
therefore answers three small questions at once, and a TPE in four dimensions learns
from a few hundred trials what one in twelve does not.

The sampler keeps one in-memory study per joint, fed from the study's finished trials:
the joint's gains as its parameters, the joint's share of the trial's value (the
`joint_values` user attribute the objective records) as its value, and the requirements
of that joint (constraints named `..._<joint>`) as its constraints. Each joint's gains
are drawn by a TPE on its own study; the trial's value stays the total, and feasibility
is still decided on every requirement of the trial. A trial without `joint_values` (a
study of an earlier version, or another objective) teaches the per-joint studies
nothing; until a joint's study holds `n_startup_trials` finished trials its gains are
drawn at random (from a stream of its own).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import optuna
from optuna.distributions import BaseDistribution
from optuna.samplers import BaseSampler, RandomSampler, TPESampler
from optuna.search_space import IntersectionSearchSpace
from optuna.storages import InMemoryStorage
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState

from .storage import held_at_warning

JOINT_VALUES = "joint_values"  # user attribute: each joint's share of the trial's value, in joint order
_JOINT = re.compile(r"^(?P<base>.+)_(?P<joint>[1-9][0-9]*)$")  # `<gain>_<joint>`, as tuning.space names them


def joint_of(name: str) -> tuple[str, int] | None:
    """`('mu', 1)` for `mu_1`; None for a name without a joint."""
    m = _JOINT.match(name)
    return (m["base"], int(m["joint"])) if m else None


def _violation(values: Sequence[float]) -> float:
    """One constraint that TPE reads as it reads them all: the sum of the violations when any is violated
    (TPE ranks infeasible trials by that sum), else the largest (feasible, <= 0)."""
    over = [v for v in values if v > 0]
    return float(sum(over)) if over else float(max(values, default=-1.0))


@dataclass
class _Joint:
    """One joint's TPE, its random start-up draws, and the trials it learns from (`history`, in trial order: at
    most `cap` + `step`; past that, the `keep_best` best and the most recent ones, `cap` in all)."""

    tpe: TPESampler
    random: RandomSampler
    cap: int | None
    keep_best: int
    step: int = 100
    history: list[FrozenTrial] = field(default_factory=list)
    storage: InMemoryStorage | None = None

    def add(self, t: FrozenTrial) -> None:
        self.history.append(t)
        if self.storage is not None:
            self._study().add_trial(t)
        if self.cap is not None and len(self.history) > self.cap + self.step:
            self.history = _kept(self.history, self.cap, self.keep_best)
            self.storage = None  # rebuilt on the next draw

    def study(self) -> optuna.Study:
        """The study TPE draws from (a Study object per draw: a Study caches its trials for its sampler)."""
        if self.storage is None:
            self.storage = InMemoryStorage()
            with held_at_warning("optuna.storages._in_memory"):  # its creation is logged at INFO
                self.storage.create_new_study([StudyDirection.MINIMIZE], "joint")
            study = self._study()
            for t in self.history:
                study.add_trial(t)
        return self._study()

    def _study(self) -> optuna.Study:
        return optuna.load_study(study_name="joint", storage=self.storage, sampler=self.tpe)


def _rank(t: FrozenTrial) -> tuple[int, float]:
    """TPE's order: feasible trials by value, then the infeasible by their violation."""
    v = t.constraints.get("violation", 0.0)
    return (1, v) if v > 0 else (0, float(t.value))


def _kept(history: list[FrozenTrial], cap: int, keep_best: int) -> list[FrozenTrial]:
    """The `keep_best` best trials and the most recent others, `cap` in all, in their order."""
    best = set(sorted(range(len(history)), key=lambda i: _rank(history[i]))[:keep_best])
    recent = [i for i in range(len(history)) if i not in best][-(cap - len(best)):]
    return [history[i] for i in sorted(best | set(recent))]


class JointwiseSampler(BaseSampler):
    """One multivariate TPE per joint, each on its joint's share of the value and its joint's requirements.

    Parameters
    ----------
    seed : int, optional
        Seeds the per-joint TPEs and the random draws (the same seed and the same history give the same
        gains).
    n_startup_trials : int
        Trials with that joint's share recorded before its TPE takes over from random draws.
    history : int or None
        Trials each joint's TPE learns from, at most: past that (and `step` more), its `keep_best` best and
        the most recent ones. TPE's cost per draw grows with its trials; it weighs the older ones less, and
        its "good" set is at most 25 trials. None: every trial.
    keep_best : int
        Of `history`, the best trials always kept.

    Notes
    -----
    Single objective only. Parameters that name no joint are drawn at random. The per-joint studies live
    in this object, rebuilt from the study on first use (a resumed study, or a worker process, learns
    from every trial the storage holds).
    """

    def __init__(self, *, seed: int | None = None, n_startup_trials: int = 10, history: int | None = 500,
                 keep_best: int = 50) -> None:
        self._seed = seed
        self._n_startup = n_startup_trials
        if history is not None and not 0 < keep_best < history:
            raise ValueError(f"history: expected more than keep_best ({keep_best}) trials, got {history}")
        self._history, self._keep_best = history, keep_best
        self._random = RandomSampler(seed=self._sub_seed(0))
        self._space = IntersectionSearchSpace()
        self._joints: dict[int, _Joint] = {}
        self._seen: set[int] = set()  # trial numbers already fed to the per-joint studies

    def _sub_seed(self, k: int) -> int | None:
        """The seed of draw stream k (0: the random draws, j: joint j's TPE)."""
        if self._seed is None:
            return None
        return int(np.random.SeedSequence([int(self._seed), k]).generate_state(1)[0])

    def reseed_rng(self) -> None:
        self._random.reseed_rng()
        for jt in self._joints.values():
            jt.tpe.reseed_rng()
            jt.random.reseed_rng()

    # ------------------------------------------------------------------ the per-joint studies
    def _joint_study(self, joint: int) -> _Joint:
        """Joint `joint`'s in-memory study, its TPE and its random start-up draws."""
        if joint not in self._joints:
            tpe = TPESampler(seed=self._sub_seed(joint), n_startup_trials=self._n_startup, multivariate=True,
                             constant_liar=False)  # its study holds finished trials only
            self._joints[joint] = _Joint(tpe, RandomSampler(seed=self._sub_seed(100 + joint)), self._history,
                                         self._keep_best)
        return self._joints[joint]

    def _feed(self, study: optuna.Study, space: dict[str, BaseDistribution]) -> None:
        """Add the study's newly finished trials with joint values to the per-joint studies, in trial order."""
        joints = sorted({j for name in space if (jn := joint_of(name)) for j in [jn[1]]})
        new = sorted((t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                      if t.number not in self._seen), key=lambda t: t.number)
        for t in new:
            self._seen.add(t.number)
            shares = t.user_attrs.get(JOINT_VALUES)
            if not isinstance(shares, list) or len(shares) < len(joints):
                continue
            cons = t.constraints
            for j in joints:
                params = {base: t.params[n] for n in t.params if (jn := joint_of(n)) and jn[1] == j
                          for base in [jn[0]]}
                dists = {base: t.distributions[n] for n in t.params if (jn := joint_of(n)) and jn[1] == j
                         for base in [jn[0]]}
                v = _violation([v for k, v in cons.items() if (jn := joint_of(k)) and jn[1] == j])
                # a feasible trial without a constraint reads the same to TPE (no violation), and costs it less
                extra = {"constraints": {"violation": v}} if v > 0 else {}
                self._joint_study(j).add(optuna.trial.create_trial(params=params, distributions=dists,
                                                                   value=float(shares[j - 1]), **extra))

    # ------------------------------------------------------------------ BaseSampler
    def infer_relative_search_space(self, study: optuna.Study, trial: FrozenTrial) -> dict[str, BaseDistribution]:
        return {n: d for n, d in self._space.calculate(study).items() if not d.single()}

    def sample_relative(self, study: optuna.Study, trial: FrozenTrial,
                        search_space: dict[str, BaseDistribution]) -> dict[str, Any]:
        if not search_space:
            return {}
        if len(study.directions) > 1:
            raise ValueError("JointwiseSampler: single objective only")
        self._feed(study, search_space)
        out: dict[str, Any] = {}
        by_joint: dict[int, dict[str, BaseDistribution]] = {}
        for name, dist in search_space.items():
            if (jn := joint_of(name)) is not None:
                by_joint.setdefault(jn[1], {})[jn[0]] = dist
        for j, sub_space in sorted(by_joint.items()):
            jt = self._joint_study(j)
            view = jt.study()  # a Study object per draw: a Study caches its trials for its sampler
            space = dict(sorted(sub_space.items()))
            drawn = jt.tpe.sample_relative(view, trial, space)
            for base, d in space.items():  # the start-up draws: random, from the joint's own stream
                if base not in drawn:
                    drawn[base] = jt.random.sample_independent(view, trial, base, d)
            out.update({f"{base}_{j}": v for base, v in drawn.items()})
        return out

    def draw(self, study: optuna.Study, distributions: Mapping[str, BaseDistribution]) -> dict[str, Any]:
        """The next trial's parameters for `distributions`, drawn without a trial: the same values the trial's
        own suggestions would get from this sampler (per-joint TPE or their start-up draws, random for a name
        without a joint). Lets the caller create the trial with its parameters in one storage write.

        Parameters
        ----------
        study : optuna.Study
            The study the trial will join.
        distributions : mapping of str to BaseDistribution
            Every parameter the trial will suggest.

        Returns
        -------
        dict
            Parameter name -> value (external representation).
        """
        placeholder = optuna.trial.create_trial(state=TrialState.RUNNING)  # nothing here reads the trial
        space = self.infer_relative_search_space(study, placeholder)
        space = {n: d for n, d in space.items() if n in distributions and d == distributions[n]}
        out = self.sample_relative(study, placeholder, space)
        for name, d in distributions.items():
            if name not in out:
                out[name] = d.low if d.single() else self.sample_independent(study, placeholder, name, d)
        return out

    def sample_independent(self, study: optuna.Study, trial: FrozenTrial, param_name: str,
                           param_distribution: BaseDistribution) -> Any:
        return self._random.sample_independent(study, trial, param_name, param_distribution)
