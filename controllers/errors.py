"""The error a closed-loop run raises when it fails (shared by the continuous and the sampled loop)."""

from __future__ import annotations

from model.errors import RunError


class SimulationError(RunError):
    """IDAS failed on a closed-loop run, or a sampled-data run diverged.

    The message names the controller and the scenario; the commands exit with code 1.
    """
