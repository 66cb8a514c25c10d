"""Optuna tuning of controller gains, and the gains YAML format.

The library's surface: `Problem` (what a trial scores), `tune(problem, ...) -> TuningResult` (the main job, in
memory unless given a storage), and `GracefulStop` (a stop the caller controls). The commands
(`python -m tuning.search`, `studies.fair`, ...) are thin layers over them; docs/python.md shows the API.
"""

import warnings as _warnings

from tqdm import TqdmWarning as _TqdmWarning

with _warnings.catch_warnings():  # the caller's filters are as they were once Optuna is imported
    # Optuna imports tqdm.auto, which in a notebook without ipywidgets warns about a bar this package never shows
    # (tune's own bar: tuning/progress.py); importing `tuning` prints nothing
    _warnings.filterwarnings("ignore", category=_TqdmWarning)
    import optuna  # noqa: F401

from .job import RUN, Interrupted, TuningResult, tune
from .problem import Problem, ProblemError
from .study import GracefulStop

__all__ = ["RUN", "GracefulStop", "Interrupted", "Problem", "ProblemError", "TuningResult", "tune"]
