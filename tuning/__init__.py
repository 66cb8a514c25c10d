"""Optuna tuning of controller gains, and the gains YAML format.

The library's surface: `Problem` (what a trial scores), `tune(problem, ...) -> TuningResult` (the main job, in
memory unless given a storage), and `GracefulStop` (a stop the caller controls). The commands
(`python -m tuning.search`, `studies.fair`, ...) are thin layers over them; docs/python.md shows the API.
"""

from .job import RUN, TuningResult, tune
from .problem import Problem, ProblemError
from .study import GracefulStop

__all__ = ["RUN", "GracefulStop", "Problem", "ProblemError", "TuningResult", "tune"]
