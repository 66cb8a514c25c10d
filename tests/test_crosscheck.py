"""The workbench against multibody engines nobody here wrote (studies/crosscheck.py, the engine models in
studies/baselines/pinocchio_delta.py and mujoco_delta.py, docs/crosscheck.md).

Pinocchio (hard forearm constraints) must agree to 1e-9 rad (it reaches 1e-12); MuJoCo's soft constraints
must show a deviation that falls as dt^2 (observed order >= 1.8 from dt and dt / 2). Each engine's tests skip,
saying so, when its package (the crosscheck extra) is not installed.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from studies import crosscheck as xc

HARD_TOL = 1e-9  # rad, the acceptance figure; the engine reaches 4e-12 (open) and 6e-13 (closed loop)
MIN_ORDER = 1.8


def needs(engine: str):
    return pytest.importorskip(
        xc.MODULES[engine],
        reason=f"{engine} is not installed (package {xc.PACKAGES[engine]!r}): the cross-check needs the "
               f"crosscheck extra, {xc.INSTALL_HINT}",
    )


@pytest.fixture(scope="module")
def workbench():
    """workbench(kind, duration) -> the Run (workbench side computed once per module)."""
    cache = {}

    def get(kind: str, duration: float = 1.0) -> xc.Run:
        key = (kind, duration)
        if key not in cache:
            cache[key] = (xc.open_loop_run if kind == "open" else xc.closed_loop_run)(duration=duration)
        return cache[key]

    return get


@pytest.fixture(scope="module")
def pinocchio_engine():
    needs("pinocchio")
    return xc.PinocchioDelta()


@pytest.mark.parametrize("engine", xc.ENGINES)
def test_engine_model_carries_the_lumped_masses_and_the_forearm_constraints(engine, robot):
    needs(engine)
    E = xc.PinocchioDelta() if engine == "pinocchio" else xc.MujocoDelta(dt=1e-4)
    P = E.params
    theta = np.array([0.3, -0.2, 0.5])
    p = robot.forward_kinematics(theta)
    q = np.r_[theta, p]
    # M s'' + g(s) = ...: M = diag(I_ly + m_b L1^2 (x3), mp + 3 m_b (x3)), g = (-(m1/2 + m_b) g L1 cos theta, 0, 0,
    # (mp + 3 m_b) g), as in model/dae.py; the engines get there from bodies, hinges and a translating platform.
    np.testing.assert_allclose(E.mass_matrix(q), np.diag([P.arm_inertia] * 3 + [P.platform_mass] * 3), atol=1e-15)
    g = np.r_[-P.arm_gravity * np.cos(theta), 0.0, 0.0, P.platform_mass * P.g]
    np.testing.assert_allclose(E.bias(q, np.zeros(6)), g, atol=1e-14)
    if engine == "pinocchio":
        c, C, _, _ = E.constraint(q, np.zeros(6))
        np.testing.assert_allclose(c, 0.0, atol=1e-14)
        # the workbench's f = L2^2 - |E - B|^2 = -c, so its Jacobian is -C
        phi = np.hstack([np.asarray(robot.phi_a(theta, p)), np.asarray(robot.phi_p(theta, p))])
        np.testing.assert_allclose(C, -phi, atol=1e-14)
    else:
        E.data.qpos[:] = q
        E.mujoco.mj_forward(E.model, E.data)
        np.testing.assert_allclose(E.data.ten_length, P.L2, atol=1e-14)  # the tendons are the forearms


def test_pinocchio_open_loop_agrees_and_sees_the_disturbance_sign(pinocchio_engine, workbench):
    run = workbench("open")
    theta, info = pinocchio_engine.simulate(run)
    dev = xc.deviation(theta, run)
    assert dev <= HARD_TOL, f"Pinocchio deviates by {dev:.3g} rad from the workbench in the open-loop run"
    assert info["drift"] < 1e-12  # the forearm constraints hold to the end
    assert np.ptp(run.theta, axis=0).min() > 0.05  # the run moves every arm
    flipped = xc.deviation(pinocchio_engine.simulate(run, sign=-1.0)[0], run)
    assert flipped > 1e-2, "the disturbance's sign is invisible in the open-loop run"


def test_pinocchio_closed_loop_agrees_with_the_law_at_every_stage(pinocchio_engine, workbench):
    run = workbench("closed")
    theta, _ = pinocchio_engine.simulate(run)
    dev = xc.deviation(theta, run)
    assert dev <= HARD_TOL, f"Pinocchio deviates by {dev:.3g} rad from the workbench in the BSMC run"
    # the sign check, on the first 0.2 s (the controller rejects most of d, but far from all of it)
    short = workbench("closed", 0.2)
    flipped = xc.deviation(pinocchio_engine.simulate(short, sign=-1.0)[0], short)
    assert flipped > 1e3 * HARD_TOL, "the disturbance's sign is invisible in the closed-loop run"


def mujoco_pair(run, dt, held=False):
    devs = [xc.deviation(xc.MujocoDelta(dt=h).simulate(run, held=held)[0], run) for h in (2.0 * dt, dt)]
    return devs, xc.observed_order(*devs)


def test_mujoco_open_loop_deviation_falls_as_dt_squared(workbench):
    needs("mujoco")
    (coarse, fine), order = mujoco_pair(workbench("open"), 5e-5)
    assert order >= MIN_ORDER, f"observed order {order:.2f} (deviations {coarse:.3g}, {fine:.3g} rad)"
    assert fine < 1e-8  # 2.9e-9 rad at dt = 5e-5 s; 1.2e-10 at 1e-5


def test_mujoco_closed_loop_deviation_falls_as_dt_squared_and_a_held_law_at_first_order(workbench):
    needs("mujoco")
    run = workbench("closed")
    (coarse, fine), order = mujoco_pair(run, 5e-5)
    assert order >= MIN_ORDER, f"observed order {order:.2f} (deviations {coarse:.3g}, {fine:.3g} rad)"
    assert fine < 2e-6
    # the law held over each step instead of evaluated at every RK4 stage: first order, and far off
    (_, held_fine), held_order = mujoco_pair(run, 5e-5, held=True)
    assert held_order < 1.4 and held_fine > 100 * fine


def test_command_prints_the_table(pinocchio_engine, capsys):
    rc = xc.main(["--engines", "pinocchio", "--duration", "0.05", "--no-sign-check"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "max |dtheta| [rad]" in out and "closed loop BSMC scenario 2" in out
    line = next(x for x in out.splitlines() if x.startswith("pinocchio_open_loop_max_dev_rad:"))
    assert float(line.split(":")[1]) <= HARD_TOL


def test_command_names_the_extra_when_an_engine_is_missing(monkeypatch, capsys):
    # None in sys.modules makes `import mujoco` fail as if it were not installed, for the command and the models
    for module in xc.MODULES.values():
        monkeypatch.setitem(sys.modules, module, None)
    assert xc.main([]) == 2
    err = capsys.readouterr().err
    assert "not installed" in err and xc.INSTALL_HINT in err
    with pytest.raises(xc.EngineMissing, match="crosscheck"):
        xc.require("mujoco")
    with pytest.raises(xc.EngineMissing, match="'pin'"):
        xc.PinocchioDelta()


def test_the_engines_stay_optional_to_import(cli_env):
    """The command and the engine models import without Pinocchio, MuJoCo or SciPy (they load them lazily)."""
    code = ("import sys\n"
            "for m in ('pinocchio', 'mujoco', 'scipy'):\n"
            "    sys.modules[m] = None\n"
            "import studies.baselines.mujoco_delta, studies.baselines.pinocchio_delta, studies.crosscheck\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=cli_env, timeout=120)
    assert r.returncode == 0, r.stderr


def test_command_refuses_bad_steps_in_one_line():
    from tuning.cli import run_cli

    assert run_cli(xc.main, ["--dt", "3e-5"]) == 2
    assert run_cli(xc.main, ["--duration", "0.0005"]) == 2
