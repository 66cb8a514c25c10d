"""One round of the interrupt tests (tests/test_interrupts.py, tests/test_notebook.py): `tune` interrupted by a
signal from outside, then what the study holds, as one JSON line. Run in a script's process or a kernel's."""

import faulthandler
import json
import os
import signal
import sys
import warnings

from tuning import Problem, tune

try:
    from tuning import Interrupted
except ImportError:  # the code before it (to show the tests failing there)
    class Interrupted(Exception):
        result = None
from tuning.storage import open_storage, study_names


def round_(i: int, jobs: int, storage: str | None, n_trials: int = 600) -> dict:
    """tune(bsmc, scenario 2, n_trials) until an interrupt (or the end); prints and returns what happened."""
    name = f"round{i}"
    out: dict = {"i": i, "jobs": jobs, "storage": bool(storage), "me": os.getpid()}
    study = None
    print(f"go {i}", flush=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            res = tune(Problem(controller="bsmc", scenarios=(2,)), n_trials=n_trials, seed=i, jobs=jobs,
                       storage=storage, study_name=name, verdict=False)
            # (the code before Interrupted returned with `interrupted` set: a stop too)
            out["how"] = "Interrupted" if res.interrupted else "finished"
            study, out["pids"] = res.study, list(getattr(res, "batch_pids", ()))
        except Interrupted as exc:
            out["how"], study, out["pids"] = "Interrupted", exc.result.study, list(exc.result.batch_pids)
        except KeyboardInterrupt:  # before the trials began (the objective's baseline runs): nothing to return
            out["how"] = "KeyboardInterrupt"
            if storage and name in study_names(open_storage(storage)):
                import optuna

                study = optuna.load_study(study_name=name, storage=open_storage(storage))
    out["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
    trials = study.trials if study is not None else []
    out["states"] = [t.state.name for t in trials]
    out["reasons"] = [str(t.user_attrs.get("fail_reason")) for t in trials if t.state.name == "FAIL"]
    print("done " + json.dumps(out), flush=True)
    return out


if __name__ == "__main__":  # python tests/interrupt_rounds.py JOBS ROUNDS [FOLDER]: the script's rounds, then one more
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test's dump of a round that hangs
    jobs, rounds = int(sys.argv[1]), int(sys.argv[2])
    folder = sys.argv[3] if len(sys.argv) > 3 else None  # odd rounds on a journal there, even ones in memory
    # the integrators built first (a cold JIT cache compiles for seconds), so that the rounds' moments land in the
    # trials; an interrupt in a build is test_interrupts.py's own case
    tune(Problem(controller="bsmc", scenarios=(2,)), n_trials=2, seed=0, jobs=1, verdict=False)
    for k in range(rounds):
        round_(k, jobs, f"journal:{folder}/j{k}.log" if folder and k % 2 else None)
    round_(rounds, jobs, None, n_trials=5)  # the next call after the interrupts works
