"""journal: trials/s on the project's journal file against stock Optuna's."""

from __future__ import annotations

import multiprocessing as mp
import statistics
import tempfile
import time
from pathlib import Path

import optuna
import pandas as pd

from studies.experiments.common import Config
from tuning.objective import Objective, TrialFailed
from tuning.space import gains_to_params
from tuning.storage import open_storage
from tuning.study import derived_seed, make_sampler

JOURNALS = ("stock Optuna: JournalStorage(JournalFileBackend(path))", "project: open_storage('journal:PATH')")


def journal_storage(kind: str, path: Path):
    """An Optuna storage on a journal file.

    Parameters
    ----------
    kind : str
        One of `JOURNALS`: stock Optuna's backend or the project's.
    path : pathlib.Path
        The journal file.

    Returns
    -------
    optuna.storages.BaseStorage
    """
    if kind == JOURNALS[0]:
        from optuna.storages import JournalStorage
        from optuna.storages.journal import JournalFileBackend

        return JournalStorage(JournalFileBackend(str(path)))  # its default lock: JournalFileSymlinkLock
    return open_storage(f"journal:{path}")


def _new_study(obj: Objective, storage) -> optuna.Study:
    study = optuna.create_study(storage=storage, sampler=make_sampler("tpe", 0, False, 12))
    study.enqueue_trial(gains_to_params("bsmc", obj.default_gains))  # the baseline first, as the search does
    return study


def one_worker(obj: Objective, kind: str, path: Path, n: int) -> float:
    """Wall time of n trials of a new study in this process (like studies.bench's bench_tuning).

    Parameters
    ----------
    obj : Objective
        The objective.
    kind : str
        One of `JOURNALS`.
    path : pathlib.Path
        The journal file.
    n : int
        Trials, the enqueued baseline included.

    Returns
    -------
    float
        s.
    """
    study = _new_study(obj, journal_storage(kind, path))
    t0 = time.perf_counter()
    study.optimize(lambda t: obj(t), n_trials=n, catch=(TrialFailed,))
    return time.perf_counter() - t0


def _worker(obj: Objective, kind: str, path: Path, name: str, n: int, w: int, barrier, queue) -> None:
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = optuna.load_study(study_name=name, storage=journal_storage(kind, path),
                              sampler=make_sampler("tpe", derived_seed(0, 0, w), False, 12))
    barrier.wait(timeout=300)
    t0 = time.monotonic()
    study.optimize(lambda t: obj(t), n_trials=n, catch=(TrialFailed,))
    queue.put((t0, time.monotonic()))


def two_workers(obj: Objective, kind: str, path: Path, n: int) -> float:
    """Wall time of n trials on one study in two forked worker processes, each opening the storage itself.

    Parameters
    ----------
    obj : Objective
        The objective.
    kind : str
        One of `JOURNALS`.
    path : pathlib.Path
        The journal file.
    n : int
        Trials, split between the workers.

    Returns
    -------
    float
        s, from the moment both workers start to the last one's end.

    Raises
    ------
    RuntimeError
        If a worker exits with a non-zero code.
    """
    name = _new_study(obj, journal_storage(kind, path)).study_name
    ctx = mp.get_context("fork")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(obj, kind, path, name, n // 2 + (w < n % 2), w, barrier, queue))
             for w in range(2)]
    for pr in procs:
        pr.start()
    spans: list[tuple[float, float]] = []
    try:
        while len(spans) < len(procs):
            try:
                spans.append(queue.get(timeout=1.0))
            except Exception:  # queue.Empty: a worker that died says nothing
                bad = [pr.exitcode for pr in procs if pr.exitcode not in (None, 0)]
                if bad:
                    raise RuntimeError(f"a journal worker exited with code {bad[0]}") from None
    finally:
        for pr in procs:
            pr.join(timeout=30)
            if pr.is_alive():
                pr.terminate()
                pr.join()
    return max(e for _, e in spans) - min(s for s, _ in spans)


def exp_journal(cfg: Config) -> tuple[str, pd.DataFrame, list[str]]:
    """journal: trials/s of a BSMC study on the project's journal file against stock Optuna's.

    Parameters
    ----------
    cfg : Config
        Repeats and sizes.

    Returns
    -------
    title : str
        The table's title, naming the setup and the baseline of `ratio`.
    table : pandas.DataFrame
        One row per variant.
    notes : list of str
        Lines printed under the table.
    """
    from tuning.workers import start_method

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    n = cfg.trials
    obj = Objective("bsmc", (2,))
    obj.baseline()  # builds the loop and the integrators before any timing
    repeat, w_repeat = min(cfg.repeat, 5), min(cfg.repeat, 3)  # each run is a whole study: fewer repeats
    two = cfg.two_workers and start_method() == "fork"
    notes = []
    times: dict[tuple[str, int], list[float]] = {(k, w): [] for w in ((1, 2) if two else (1,)) for k in JOURNALS}
    counts: dict[tuple[str, int], int] = {}
    with tempfile.TemporaryDirectory(prefix="delta-exp-journal-") as tmp:
        one_worker(obj, JOURNALS[1], Path(tmp) / "warm.log", min(n, 20))  # warm-up: imports, TPE
        for r in range(repeat):
            for workers in (1, 2) if two else (1,):
                if workers == 2 and r >= w_repeat:
                    continue
                for i, kind in enumerate(JOURNALS):
                    path = Path(tmp) / f"r{r}-w{workers}-{i}.log"
                    run = one_worker if workers == 1 else two_workers
                    times[(kind, workers)].append(run(obj, kind, path, n))
                    summary = optuna.get_all_study_summaries(journal_storage(kind, path), include_best_trial=False)
                    counts[(kind, workers)] = summary[0].n_trials
        folder = tmp
    rows = []
    for (kind, workers), ts in times.items():
        base = statistics.median(times[(JOURNALS[0], workers)])
        rate = [n / t for t in ts]
        rows.append({"storage": kind, "workers": workers, "runs": len(ts), "trials": counts[(kind, workers)],
                     "trials/s median": statistics.median(rate), "trials/s min": min(rate),
                     "trials/s max": max(rate), "wall median [s]": statistics.median(ts),
                     "ratio (trials/s)": statistics.median(rate) / (n / base)})
    if two:
        one = {k: statistics.median([n / t for t in times[(k, 1)]]) for k in JOURNALS}
        for k in JOURNALS:
            notes.append(f"2 workers against 1, {k.split(':')[0]}: "
                         f"{statistics.median([n / t for t in times[(k, 2)]]) / one[k]:.2f}x")
    elif cfg.two_workers:
        notes.append("2 workers skipped: they are forked, and fork is not safe here (tuning.workers.start_method)")
    notes.append(f"journal files in {folder} (a temporary folder, removed at the end)")
    title = (f"journal: {n}-trial BSMC study, scenario 2, TPE (seed 0), default gains enqueued first, "
             f"Objective('bsmc', (2,)); 1 worker in this process ({repeat} runs)"
             + (f"; 2 forked worker processes (sampler seeds derived_seed(0, 0, w)), timed from both starting to the "
                f"last finishing ({w_repeat} runs)" if two else "")
             + "; each run a fresh file; ratio: against stock Optuna with as many workers")
    return title, pd.DataFrame(rows), notes

