"""An interrupt always stops (docs/python.md, "Stopping"): a SIGINT reaching `tune` from outside, with Python's own
handler (no GracefulStop), stops the run within the running trial, leaves no trial RUNNING, fails the interrupted
trial as interrupted (never as an integrator failure), and the next call works. CasADi swallowed such an interrupt
inside its integrator before (model/interrupt.py)."""

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
MOMENTS = [float(x) for x in np.linspace(0.05, 1.5, 10)]  # s after a round starts: 10 moments over its first seconds
STOP_WITHIN = 3.0  # s from the signal to the round's report


def check_round(out: dict, jobs: int) -> None:
    """What every interrupted round must show."""
    assert out["how"] in ("Interrupted", "KeyboardInterrupt"), out  # it stopped, and said so
    assert "RUNNING" not in out["states"], out
    assert len(out["reasons"]) <= jobs, out  # the batch's trials at most
    assert all(r.startswith("interrupted") for r in out["reasons"]), out  # never "integrator failed"


def test_interruptible_raises_the_interrupt_a_casadi_call_would_swallow():
    """A SIGINT during an integrator call: called directly (in the main thread), CasADi catches it and the call
    fails as a RuntimeError; through `interruptible` the call completes and KeyboardInterrupt is raised after."""
    import casadi as ca

    from model.interrupt import interruptible

    x = ca.SX.sym("x", 2)
    F = ca.integrator("osc", "cvodes", {"x": x, "ode": ca.vertcat(x[1], -x[0])}, 0.0,
                      list(np.linspace(0.0, 400.0, 2)), {"max_num_steps": 10**8, "reltol": 1e-12, "abstol": 1e-12})
    t0 = time.perf_counter()
    F(x0=[1.0, 0.0])
    took = time.perf_counter() - t0  # one call: the signal lands in its first quarter
    assert took > 0.05, f"the call takes {took:.3f} s: too short to land a signal in"

    def fire():
        time.sleep(took / 4)
        os.kill(os.getpid(), signal.SIGINT)

    seen = {}
    for how, call in (("direct", lambda: F(x0=[1.0, 0.0])), ("interruptible", lambda: interruptible(F, x0=[1.0, 0.0]))):
        timer = threading.Thread(target=fire)
        timer.start()
        try:
            call()
            seen[how] = "returned"
        except KeyboardInterrupt:
            seen[how] = "KeyboardInterrupt"
        except RuntimeError:
            seen[how] = "RuntimeError"
        finally:
            timer.join()
            time.sleep(0.05)  # a KeyboardInterrupt left pending lands here, not in the next case
    assert seen == {"direct": "RuntimeError", "interruptible": "KeyboardInterrupt"}, seen


@pytest.mark.parametrize("jobs", [1, 2])
def test_sigint_at_ten_moments_stops_a_script_every_time(tmp_path, cli_env, jobs):
    """A script runs tune(n_trials=600) ten times; SIGINT to its process group (a terminal's Ctrl-C) at ten moments
    over the first 1.5 s of each, in memory and on a journal in turn: every round stops within 3 s with the study
    consistent, the script's next tune()
    completes, and the process never crashes (no SystemError, no CasADi `rhs failed: KeyboardInterrupt`)."""
    proc = subprocess.Popen([sys.executable, str(HERE / "interrupt_rounds.py"), str(jobs), str(len(MOMENTS)),
                             str(tmp_path)], cwd=tmp_path, env=cli_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # its own group
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True)
    reader.start()

    def line(timeout: float) -> str:
        try:
            return lines.get(timeout=timeout).strip()
        except queue.Empty:
            proc.send_signal(signal.SIGUSR1)  # its threads' stacks on stderr (faulthandler)
            time.sleep(1.0)
            proc.kill()
            raise AssertionError(f"no line from the script within {timeout} s; stderr: {proc.stderr.read()}")

    rounds = []
    try:
        for k, moment in enumerate(MOMENTS):
            assert line(120) == f"go {k}"
            time.sleep(moment)
            os.killpg(proc.pid, signal.SIGINT)  # to the group, as a terminal's Ctrl-C (its compiler included)
            sent = time.monotonic()
            done = line(60)
            waited = time.monotonic() - sent
            out = json.loads(done.removeprefix("done "))
            rounds.append((moment, waited, out))
        assert line(120) == f"go {len(MOMENTS)}"
        last = json.loads(line(120).removeprefix("done "))
    finally:
        err = proc.communicate(timeout=60)[1]
    for moment, waited, out in rounds:
        check_round(out, jobs)
        assert waited < STOP_WITHIN, (moment, waited, out)
    assert sum(out["how"] == "Interrupted" for _, _, out in rounds) >= len(MOMENTS) - 2  # most land in the trials
    assert last["how"] == "finished" and last["states"] == ["COMPLETE"] * 5, last
    assert proc.returncode == 0, err
    for bad in ("Traceback", "SystemError", "rhs failed"):
        assert bad not in err, err


def test_a_ctrl_c_during_a_jit_build_is_an_interrupt_not_a_failed_compilation(tmp_path, cli_env):
    """A cold JIT cache: the first integrator compiles for seconds, through CasADi's system(), which ignores SIGINT
    in the process meanwhile. The group's SIGINT ends the compiler, whose wrapper leaves its mark: the build raises
    KeyboardInterrupt; it does not fall back to the interpreted graph with a JitWarning and go on."""
    env = dict(cli_env, DELTA_JIT_CACHE=str(tmp_path / "jit"))  # empty: this build compiles
    code = ("import sys, warnings\n"
            "from controllers import simulate\n"
            "warnings.simplefilter('always')\n"
            "print('go', flush=True)\n"
            "try:\n"
            "    simulate('pd', scenario=1, duration=2.0)\n"
            "    print('finished', flush=True)\n"
            "except KeyboardInterrupt as exc:\n"
            "    print('KeyboardInterrupt', exc, flush=True)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert proc.stdout.readline().strip() == "go"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until the compiler runs: a gcc child of the wrapper
        kids = subprocess.run(["pgrep", "-g", str(proc.pid), "-x", "cc1"], capture_output=True, text=True).stdout
        if kids.strip():
            break
        time.sleep(0.01)
    else:
        proc.kill()
        pytest.fail("no compiler ran within 60 s")
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert out.startswith("KeyboardInterrupt"), out + err
    assert "JitWarning" not in err and "running interpreted" not in err, err
