"""The library in a real Jupyter kernel (ipykernel driven by jupyter_client, the `test` extra): nothing printed on
import, a kernel interrupt always stops `tune` (jobs 1 and 2), the next cell works, jobs=2 runs on two processes,
progress=True is a widget. docs/python.md, "In a notebook"."""

import json
import queue
import time
from pathlib import Path

import pytest

from tests.test_interrupts import MOMENTS, STOP_WITHIN, check_round

jupyter_client = pytest.importorskip("jupyter_client")
pytest.importorskip("ipykernel")

HERE = Path(__file__).resolve().parent


class Kernel:
    """A python3 kernel (ipykernel) and a client: `run(code)` executes a cell and returns its messages."""

    def __init__(self, cwd: Path, env: dict) -> None:
        self.km = jupyter_client.KernelManager(kernel_name="python3")
        self.km.start_kernel(env=env, cwd=str(cwd))
        self.kc = self.km.client()
        self.kc.start_channels()
        self.kc.wait_for_ready(timeout=120)

    def run(self, code: str, timeout: float = 300, interrupt_after_go: float | None = None) -> dict:
        """The cell's streams (stdout, stderr), error name, display data's MIME types, and with
        interrupt_after_go: s from the kernel interrupt to the cell's end."""
        msg_id = self.kc.execute(code)
        out = {"stdout": "", "stderr": "", "error": None, "mime": [], "stopped_in": None}
        sent = None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                m = self.kc.get_iopub_msg(timeout=0.01)
            except queue.Empty:
                continue
            if m["parent_header"].get("msg_id") != msg_id:
                continue
            kind, content = m["msg_type"], m["content"]
            if kind == "stream":
                out[content["name"]] += content["text"]
                if interrupt_after_go is not None and sent is None and "go " in out["stdout"]:
                    time.sleep(interrupt_after_go)
                    self.km.interrupt_kernel()  # SIGINT to the kernel's process group, as Jupyter's stop button
                    sent = time.monotonic()
            elif kind == "error":
                out["error"] = content["ename"]
            elif kind in ("display_data", "update_display_data"):
                out["mime"] += list(content["data"])
            elif kind == "status" and content["execution_state"] == "idle":
                if sent is not None:
                    out["stopped_in"] = time.monotonic() - sent
                return out
        raise AssertionError(f"the cell did not end within {timeout} s: {out}")

    def close(self) -> None:
        self.kc.stop_channels()
        self.km.shutdown_kernel(now=True)


def done_line(stdout: str) -> dict:
    return json.loads(next(x for x in stdout.splitlines() if x.startswith("done ")).removeprefix("done "))


@pytest.fixture(scope="module")
def kernel(tmp_path_factory, cli_env_module):
    k = Kernel(tmp_path_factory.mktemp("kernel"), cli_env_module)
    setup = k.run(f"import sys; sys.path.insert(0, {str(HERE)!r})\n"
                  "from interrupt_rounds import round_\n"
                  "from tuning import Problem, tune\n"
                  # the integrators built first, as in the script's test (a cold JIT cache compiles for seconds)
                  "tune(Problem(controller='bsmc', scenarios=(2,)), n_trials=2, jobs=1, verdict=False)\n")
    assert setup["error"] is None, setup
    yield k
    k.close()


@pytest.fixture(scope="module")
def cli_env_module():
    from tests.conftest import subprocess_env

    return subprocess_env()  # cli_env's, for the module's one kernel


def test_importing_tuning_prints_nothing_in_a_kernel_without_ipywidgets(tmp_path, cli_env_module):
    """Optuna's import of tqdm.auto warns (TqdmWarning: IProgress not found) in a kernel without ipywidgets: shown
    for `import optuna` first, not for `import tuning` first."""
    block = "import sys; sys.modules['ipywidgets'] = None\n"  # as if it were not installed
    seen = {}
    for first in ("optuna", "tuning"):
        k = Kernel(tmp_path, cli_env_module)
        try:
            seen[first] = k.run(block + f"import {first}\nimport tuning\n")
        finally:
            k.close()
    assert "IProgress not found" in seen["optuna"]["stderr"], seen  # the warning is real here
    assert seen["tuning"]["stdout"] == seen["tuning"]["stderr"] == "" and seen["tuning"]["error"] is None, seen


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_kernel_interrupt_at_ten_moments_always_stops_tune(kernel, tmp_path, jobs):
    """tune(n_trials=600) interrupted from the kernel at ten moments over its first 1.5 s (in memory, then on a
    journal, in turn): every cell ends within 3 s with the study consistent and no trial failed as an integrator
    failure; the next cell's tune() completes."""
    hows = []
    for k, moment in enumerate(MOMENTS):
        url = f"journal:{tmp_path / f'j{k}.log'}" if k % 2 else None
        cell = kernel.run(f"round_({k}, {jobs}, {url!r})", interrupt_after_go=moment)
        assert cell["error"] is None, cell  # round_ catches the interrupt and reports
        out = done_line(cell["stdout"])
        check_round(out, jobs)
        assert cell["stopped_in"] < STOP_WITHIN, (moment, cell)
        hows.append(out["how"])
    assert hows.count("Interrupted") >= len(MOMENTS) - 2, hows  # most land in the trials, with a study to check
    last = done_line(kernel.run(f"round_(99, {jobs}, None, n_trials=5)")["stdout"])
    assert last["how"] == "finished" and last["states"] == ["COMPLETE"] * 5, last


def test_jobs_2_in_a_kernel_runs_on_two_processes_or_says_why(kernel):
    """A kernel has live threads, so no helper is forked: one is started instead (a fresh interpreter, ready within
    a second or so), and a run long enough has trials evaluated by that second process; else one RunWarning says
    why."""
    out = done_line(kernel.run("round_(100, 2, None, n_trials=240)")["stdout"])
    assert out["how"] == "finished"
    warned = [w for w in out["warnings"] if w.startswith("RunWarning")]
    helpers = [p for p in out["pids"] if p != out["me"]]  # processes beside the kernel that evaluated trials
    assert len(helpers) == 1 and not warned, out  # here the helper can start: it must take trials, unwarned


def test_progress_is_a_widget_in_a_kernel(kernel):
    pytest.importorskip("ipywidgets")
    cell = kernel.run("r = tune(Problem(controller='pd', scenarios=(1,), duration=2.0), n_trials=3, progress=True, "
                      "verdict=False)")
    assert cell["error"] is None, cell
    assert "application/vnd.jupyter.widget-view+json" in cell["mime"], cell
