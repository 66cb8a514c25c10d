import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# The tests' own JIT cache, kept between runs (git-ignored with .pytest_cache/): a run depends on nothing in
# the user's home folder, and a warm run compiles nothing. Set before any build, so subprocesses inherit it.
JIT_CACHE = ROOT / ".pytest_cache" / "jit"
os.environ["DELTA_JIT_CACHE"] = str(JIT_CACHE)
# a developer's own storage must never reach a test's subprocess
os.environ.pop("DELTA_STORAGE", None)

# The test process is set up as a command's (tuning.search.main) would be: no tqdm monitor thread, since the
# tuner's workers fork only while no other thread runs (tuning.workers.start_method).
from tqdm import tqdm  # noqa: E402

tqdm.monitor_interval = 0

try:  # property-based tests: no deadline (a deadline is a timing assertion); in CI the same examples every run
    from hypothesis import settings as _hypothesis

    _hypothesis.register_profile("dev", deadline=None)
    _hypothesis.register_profile("ci", deadline=None, derandomize=True, print_blob=True)
    _hypothesis.load_profile("ci" if os.environ.get("CI") else "dev")
except ImportError:  # the `test` extra installs it
    pass


@pytest.fixture(autouse=True)
def _process_state_restored():
    """A command's main() run in this process keeps what a CLI process keeps (its Ctrl-C handlers, Optuna's
    verbosity, tqdm's monitor, a warnings filter); put pytest's back after every test, so that a Ctrl-C still
    stops the test run and no test sees another's settings."""
    import signal
    import warnings

    import optuna
    from tqdm import tqdm

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    verbosity, monitor, filters = optuna.logging.get_verbosity(), tqdm.monitor_interval, list(warnings.filters)
    yield
    for sig, handler in handlers.items():
        signal.signal(sig, handler)
    optuna.logging.set_verbosity(verbosity)
    tqdm.monitor_interval = monitor
    warnings.filters[:] = filters


@pytest.fixture(scope="session")
def robot():
    from model import DeltaRobot

    return DeltaRobot()


@pytest.fixture(scope="session")
def closed_loop():
    """closed_loop(controller, settings=None, params=None, nominal=None, **controller_options) -> a ClosedLoop
    built once per session for those arguments (each builds its integrators on first use and keeps them); without
    controller options, the library's own `shared_loop`, so that the tests' loops and those of the tuning jobs they
    run in this process are the same. Tests share them: a loop's integrators hold no state between calls."""
    from controllers.closed_loop import ClosedLoop, shared_loop
    from model import DeltaParams
    from model.scenarios import LoopSettings

    cache = {}

    def get(controller, settings=None, params=None, nominal=None, **controller_options):
        settings = (settings or LoopSettings()).resolved("reduced")
        params = params or DeltaParams()
        key = (controller, settings, params, nominal, tuple(sorted(controller_options.items())))
        if key not in cache:  # kept here too: shared_loop keeps only the most recent few
            cache[key] = (ClosedLoop(controller, settings, params=params, nominal=nominal,
                                     controller_options=dict(controller_options)) if controller_options
                          else shared_loop(controller, settings, params, nominal))
        return cache[key]

    return get


@pytest.fixture(scope="session")
def loops(closed_loop):
    """One ClosedLoop per controller with the default settings, shared by the session."""
    from controllers import CONTROLLERS

    return {name: closed_loop(name) for name in CONTROLLERS}


@pytest.fixture(scope="session")
def loop_for(closed_loop):
    """loop_for(controller, scenario) -> the ClosedLoop built for the scenario's settings (cached)."""
    from model.scenarios import get_scenario

    def get(name, scenario):
        sc = scenario if hasattr(scenario, "settings") else get_scenario(scenario)
        return closed_loop(name, sc.settings)

    return get


def subprocess_env() -> dict:
    """The environment of a test's subprocess (a command, a script, a kernel): this checkout first on the path,
    Agg plots, no developer's storage."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    env.pop("DELTA_STORAGE", None)
    return env


@pytest.fixture
def cli_env():
    return subprocess_env()
