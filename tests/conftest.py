import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def robot():
    from model import DeltaRobot

    return DeltaRobot()


@pytest.fixture(scope="session")
def loops():
    """One ClosedLoop per controller, shared by the session (each builds its integrators once)."""
    from controllers import CONTROLLERS
    from controllers.closed_loop import ClosedLoop

    return {name: ClosedLoop(name) for name in CONTROLLERS}


@pytest.fixture
def cli_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env
