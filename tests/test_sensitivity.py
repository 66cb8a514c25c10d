"""studies.sensitivity: AD through CVODES against central differences, the parameter mapping, the CLI contract."""

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from checks import assert_png

from controllers.bsmc import BSMCGains
from controllers.pd import PDGains
from model.dae import c_compiler_available
from model.scenarios import get_scenario
from studies.sensitivity import REFERENCE_SIZES, TOLERANCE, Sensitivity, agreement, main
from tuning.cli import run_cli
from tuning.gains_io import GainsFile

# Measured worst |AD - FD| / largest |AD| of the panel, scenario 2, over the four controllers: cost 4.8e-6
# (PD's plant panel), RMS 4e-4 (PD's plant panel; 2e-4 for the others). The bounds below leave a margin of
# 20 and 2.5 and still catch a 1 % error on any row as large as a tenth of its panel's largest (1e-3 of it).
COST_TOL = 1e-4
RMS_TOL = TOLERANCE
# and on the rows that matter (at least a tenth of the panel's largest) the cost is right to 1e-4 relative
# (measured worst 3e-5, PD)
COST_REL_TOL = 1e-4


@pytest.fixture(scope="module")
def sens():
    cache = {}

    def get(controller, scenario=2):
        if (controller, scenario) not in cache:
            s = Sensitivity(controller, None, scenario)
            y0, ad, _ = s.ad()
            fd, _ = s.fd()
            cache[controller, scenario] = (s, y0, ad, fd)
        return cache[controller, scenario]

    return get


def _panel_error(s, ad, fd):
    """Per panel: the worst |AD - FD| over the largest |AD|, each output (row of ad) on its own."""
    panels = np.array([d.panel for d in s.directions])
    out = {}
    for p in ("gains", "plant"):
        a, f = ad[:, panels == p], fd[:, panels == p]
        out[p] = float(np.max(np.abs(a - f) / np.max(np.abs(a), axis=1, keepdims=True)))
    return out


@pytest.mark.parametrize("controller", ["pd", "bsp", "bsmc", "bsmc-lyap"])
def test_ad_matches_central_differences(controller, sens):
    """The cost and the RMS requirement (each joint), scenario 2, every gain and plant row."""
    s, y0, ad, fd = sens(controller)
    assert len(s.directions) == 3 * len(s.gains.diagonal) + len(s.gains.scalars) + 7
    assert np.all(np.isfinite(ad)) and np.all(np.isfinite(fd)) and np.all(np.isfinite(y0))
    cost = _panel_error(s, ad[:1], fd[:1])
    rms = _panel_error(s, ad[1:], fd[1:])
    assert max(cost.values()) < COST_TOL, cost
    assert max(rms.values()) < RMS_TOL, rms
    panels = np.array([d.panel for d in s.directions])
    for p in ("gains", "plant"):
        m = panels == p
        big = m & (np.abs(ad[0]) >= 0.1 * np.max(np.abs(ad[0, m])))
        assert np.all(np.abs(ad[0, big] - fd[0, big]) <= COST_REL_TOL * np.abs(ad[0, big])), (p, ad[0, big], fd[0, big])
    # the check is not vacuous: a 1 % error on the largest row fails it
    panels_ok = agreement(ad * np.where(np.arange(ad.shape[1]) == np.argmax(np.abs(ad[0])), 1.01, 1.0), fd, panels)[2]
    assert not panels_ok[0].all()


def test_rms_is_the_requirement_metric(sens, loops):
    """The integral RMS after 1 s is what the tuner reads on its 1 ms grid (tuning.requirements `rms`)."""
    for controller in ("pd", "bsmc"):
        s, y0, _, _ = sens(controller)
        tracked = loops[controller].run(scenario=2, track=True).rms_late
        np.testing.assert_allclose(y0[1:], tracked, rtol=1e-3)


def test_directions_are_the_scenario_parameters(sens):
    """Each plant row moves p exactly as the same change of the scenario's drive does (log form: a relative
    change; else per reference size); the gains rows are k_i e_i; no plant row touches the gains."""
    s = sens("bsmc")[0]
    loop, p0, rows = s.loop, s.p0, {d.name: d.vector for d in s.directions}
    g = s.gains

    def moved(**changes):
        scale = changes.pop("scale", 1.0)
        return loop.parameters(g, get_scenario(2, scale=scale, **changes)) - p0

    h = 1e-3
    np.testing.assert_allclose(moved(m_load=h), h / REFERENCE_SIZES["m_load"][0] * rows["m_load"], atol=1e-15)
    np.testing.assert_allclose(moved(mismatch_m1=1 + h), h * rows["m1"], atol=1e-14)
    np.testing.assert_allclose(moved(mismatch_m_b=1 + h), h * rows["m2"], atol=1e-14)
    np.testing.assert_allclose(moved(mismatch_I_ly=1 + h), h * rows["I_ly"], atol=1e-15)
    np.testing.assert_allclose(moved(scale=1 + h), h * rows["disturbance scale"], atol=1e-15)
    np.testing.assert_allclose(moved(viscous=h), h / REFERENCE_SIZES["viscous"][0] * rows["viscous"], atol=1e-15)
    np.testing.assert_allclose(moved(coulomb=h), h / REFERENCE_SIZES["coulomb"][0] * rows["coulomb"], atol=1e-15)
    # m2 is the forearm pair: m_b = m2 / 2 at B_i (arm inertia) and E_i (platform), both in the arm gravity
    P = loop.plant.params
    phys = loop.layout.unpack(rows["m2"])["phys"]
    np.testing.assert_allclose(phys, P.m2 * np.array([0.5 * P.L1**2, 1.5, 0.5 * P.g * P.L1]), rtol=1e-12)
    k = g.vector()
    for i, d in enumerate(s.directions[: k.size]):
        assert d.panel == "gains"
        np.testing.assert_array_equal(loop.layout.unpack(d.vector)["gains"], np.where(np.arange(k.size) == i, k, 0))
    for d in s.directions[k.size :]:
        assert d.panel == "plant" and not loop.layout.unpack(d.vector)["gains"].any()


def test_the_controller_model_stays_nominal(sens):
    """A plant row changes the plant only: the law's command at a state is the same, a gain row changes it."""
    s = sens("bsmc")[0]
    x = s.x0.copy()
    x[:6] += [0.01, -0.02, 0.03, 0.1, 0.2, -0.1]  # theta, theta' of the ode plant

    def cmd(p):
        return np.asarray(s.loop.outputs(t=0.5, x=x, z=np.zeros(0), p=p)["tau_cmd"]).ravel()

    base = cmd(s.p0)
    changed = {d.name: not np.array_equal(cmd(s.p0 + 0.1 * d.vector), base) for d in s.directions}
    assert not any(v for name, v in changed.items() if name in {d.name for d in s.directions if d.panel == "plant"})
    assert sum(changed.values()) >= 12  # the gains do reach the law (13 rows)


def test_scenario_1_zero_nominals_use_reference_sizes(sens):
    s, y0, ad, fd = sens("pd", 1)
    by = {d.name: d for d in s.directions}
    assert by["m_load"].scaling == "x 0.1 kg" and by["viscous"].scaling == "x 0.1 N m s/rad"
    assert by["coulomb"].scaling == "x 0.1 N m" and by["disturbance scale"].scaling.startswith("x 1 ")
    assert by["m1"].scaling == "x m1" and by["kp_1"].scaling == "x k"
    cost = _panel_error(s, ad[:1], fd[:1])
    assert max(cost.values()) < COST_TOL, cost


def test_agreement_rule():
    ad = np.array([[1.0, 0.01, np.nan, 0.5]])
    fd = np.array([[1.0005, 0.0105, 1.0, 0.6]])
    rel, of_max, ok = agreement(ad, fd, np.array(["a", "a", "a", "b"]))
    # row 2: 5 % relative, but 5e-4 of the panel's largest: passes; NaN: not checked; row 4 alone in its panel
    assert ok[0].tolist() == [True, True, True, False]
    assert np.isnan(rel[0, 2]) and of_max[0, 1] == pytest.approx(5e-4)


def test_cli_writes_tables_and_figure(tmp_path, capsys):
    out = tmp_path / "sens"
    assert run_cli(main, ["--controller", "pd", "--scenario", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "wall time" in text and "every row agrees" in text and "m_load 0.1 kg" in text
    stem = out / "pd-s1-default_gains"
    df = pd.read_csv(f"{stem}.csv")
    assert df["panel"].tolist() == ["gains"] * 6 + ["plant"] * 7
    assert set(df["parameter"]) >= {"kp_1", "kd_3", "m_load", "m1", "m2", "I_ly", "disturbance scale", "viscous",
                                    "coulomb"}
    for _, g in df.groupby("panel"):
        mag = g["d cost AD [rad^2 s]"].abs().to_numpy()
        assert np.all(np.diff(mag) <= 0)
    assert df["agrees"].all()
    md = (out / "pd-s1-default_gains.md").read_text()
    assert "| d cost AD [rad^2 s] |" in md and "d rms_1 FD [mrad]" in md
    assert_png(out / "pd-s1-default_gains.png")


@pytest.mark.parametrize("argv", [
    ["--scenario", "3"], ["--scenario", "4"], ["--controller", "bsmc", "--gains", "PD"], ["--gains", "MISSING"],
    ["--gains", "BAD"], ["--duration", "2.5"], ["--fd-step", "0"],
])
def test_bad_input_exits_2_and_creates_nothing(argv, tmp_path, capsys):
    GainsFile("pd", PDGains()).write(tmp_path / "pd.yaml")
    (tmp_path / "bad.yaml").write_text("controller: bsmc\ngains: {mu: [1.0, 2.0]}\n")
    paths = {"PD": tmp_path / "pd.yaml", "MISSING": tmp_path / "missing.yaml", "BAD": tmp_path / "bad.yaml"}
    argv = [str(paths.get(a, a)) for a in argv]
    out = tmp_path / "out"
    assert run_cli(main, argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, err  # one line
    assert not out.exists()


@pytest.mark.parametrize("argv", [["--scenario", "5"], ["--controller", "lqr"]])
def test_unknown_choices_exit_2(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's exit, as `python -m` would end
        main(argv + ["--out", str(tmp_path / "out")])
    assert exc.value.code == 2 and not (tmp_path / "out").exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err and argv[0] in err, err  # one line naming the option


def test_bsmc_paper_gains_command(tmp_path, cli_env):
    """The issue's command: BSMC (13 gains + 7 plant rows), scenario 2, every row agrees."""
    gains = GainsFile("bsmc", BSMCGains()).write(tmp_path / "paper.yaml")
    work = tmp_path / "work"
    work.mkdir()
    r = subprocess.run([sys.executable, "-m", "studies.sensitivity", "--gains", str(gains), "--scenario", "2",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, env=cli_env, timeout=120,
                       cwd=work)
    assert r.returncode == 0, r.stderr
    assert list(work.iterdir()) == []  # the derivative integrators' generated C stays out of the caller's folder
    df = pd.read_csv(tmp_path / "out" / "bsmc-s2-paper.csv")
    assert (df["panel"] == "gains").sum() == 13 and (df["panel"] == "plant").sum() == 7
    assert df["agrees"].all() and "wall time" in r.stdout
    assert df.iloc[0]["parameter"] == "c1_3"  # the paper gains' most sensitive, d ISE / d log c1_3 ~ -0.0146


@pytest.mark.skipif(not c_compiler_available(), reason="no C compiler: no JIT, nothing would be written anyway")
def test_library_calls_leave_the_callers_folder_empty(tmp_path, monkeypatch):
    """Sensitivity used from Python (not the CLI): the first AD and tight-tolerance calls build derivative
    integrators, and CasADi writes their C source into the current directory unless the call moves away."""
    monkeypatch.chdir(tmp_path)
    s = Sensitivity("pd", scenario=1, duration=2.0)
    s.ad()
    s.values(tight=True)
    assert list(tmp_path.iterdir()) == []
