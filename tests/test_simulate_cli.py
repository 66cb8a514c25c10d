import math
import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from controllers import get_controller
from controllers.results import CSV_COLUMNS
from model import DeltaParams
from studies.simulate import main, simulate
from tuning import search
from tuning.cli import run_cli
from tuning.gains_io import GainsFile, load_gains
from tuning.verdict import SHOWN


def run(args, env, **kw):
    return subprocess.run([sys.executable, "-m", "studies.simulate", *args], capture_output=True, text=True,
                          env=env, timeout=300, **kw)


def test_csv_columns_grid_and_units(tmp_path, cli_env):
    csv = tmp_path / "run.csv"
    png = tmp_path / "run.png"
    r = run(["--controller", "bsmc", "--scenario", "2", "--duration", "2", "--dt", "0.01",
             "--csv", str(csv), "--plot", str(png)], cli_env)
    assert r.returncode == 0, r.stderr
    assert "conv [s]" in r.stdout and "rms after 1 s [mrad]" in r.stdout and "bsmc" in r.stdout  # units in headers
    df = pd.read_csv(csv)
    assert list(df.columns[: len(CSV_COLUMNS)]) == CSV_COLUMNS
    assert list(df.columns[len(CSV_COLUMNS):]) == ["tau_cmd1", "tau_cmd2", "tau_cmd3"]
    np.testing.assert_allclose(df["t"], np.linspace(0, 2, 201), atol=1e-12)
    np.testing.assert_allclose(df["err1"], df["theta1"] - df["theta1_ref"], atol=1e-9)
    np.testing.assert_allclose(df["tau1"], df["tau_cmd1"])
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_metrics_equal_the_library_run(capsys):
    res = simulate("bsmc-lyap", 1, duration=2.0, dt=0.01)
    assert main(["--controller", "bsmc-lyap", "--scenario", "1", "--duration", "2", "--dt", "0.01"]) == 0
    out = capsys.readouterr().out
    ise = res.metrics()["ise"].iloc[0]
    assert f"{ise:.4g}" in out


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--controller", "lqr"], "invalid choice"),
        (["--scenario", "99"], "scenario 99 does not exist"),
        (["--duration", "0"], "--duration"),
        (["--duration", "-3"], "--duration"),
        (["--dt", "0"], "--dt"),
        (["--gains", "GAINS"], "gains"),
        (["--params", "PARAMS"], "unreachable"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, needle, tmp_path, cli_env):
    bad_gains = tmp_path / "g.yaml"
    bad_gains.write_text("controller: bsmc\ngains: {mu: [1, 2]}\n")
    short = tmp_path / "p.yaml"
    short.write_text("L1: 0.05\nL2: 0.5\n")  # the forearm cannot reach the path
    args = [str(bad_gains) if a == "GAINS" else str(short) if a == "PARAMS" else a for a in args]
    r = run(args, cli_env)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) <= 3 and "Traceback" not in r.stderr
    assert needle in r.stderr


def test_gains_yaml_for_other_controller(tmp_path, cli_env):
    g = tmp_path / "pd.yaml"
    g.write_text("controller: pd\ngains: {kp: [100, 100, 100], kd: [10, 10, 10]}\n")
    r = run(["--controller", "bsmc", "--gains", str(g), "--duration", "0.1"], cli_env)
    assert r.returncode == 2 and "not 'bsmc'" in r.stderr
    r = run(["--controller", "pd", "--gains", str(g), "--duration", "0.1"], cli_env)
    assert r.returncode == 0, r.stderr


# ---------------------------------------------------------------- --gains replays what the YAML records
VERDICT_ROW = re.compile(r"^\s*(?P<scenario>\d+)\s+(?P<metric>\w+) \[[^\]]+\]\s+(?P<joint>\S+)\s+(?P<baseline>\S+)"
                         r"\s+(?P<value>\S+)\s+(?P<requirement>objective|none|<= \S+)\s+(?P<verdict>\S+)\s*$")
PRINTED_REL = 1e-3  # the table prints 4 significant digits: at most 5e-4 relative from rounding


def printed_verdict(out: str) -> dict[tuple[str, str], dict]:
    """The verdict table `studies.simulate` printed, back in SI units: (metric, joint) -> value, baseline,
    bound (NaN: none), verdict."""
    head = out.index("verdict against the default gains")
    rows = {}
    for line in out[head:].splitlines()[2:]:
        m = VERDICT_ROW.match(line)
        assert m, f"not a verdict row: {line!r}"
        f = SHOWN[m["metric"]][2] if m["metric"] in SHOWN else 1.0

        def si(text, f=f):
            return math.nan if text in ("never", "objective", "none") else float(text.removeprefix("<= ")) / f

        rows[m["metric"], m["joint"]] = {"value": si(m["value"]), "baseline": si(m["baseline"]),
                                         "bound": si(m["requirement"]), "verdict": m["verdict"]}
    return rows


def close(printed: float, recorded: float | None) -> bool:
    recorded = math.nan if recorded is None else recorded
    if math.isnan(printed) or math.isnan(recorded):
        return math.isnan(printed) and math.isnan(recorded)
    return printed == pytest.approx(recorded, rel=PRINTED_REL, abs=1e-12)


def test_gains_replay_prints_the_verdict_the_tuning_recorded(tmp_path, capsys):
    """The stated requirements and torque limit (none of them the default rule) come from the YAML, not from
    flags: conv off, an rms bound, a peak limit far above the paper gains' 6,370 N m."""
    out = tmp_path / "g.yaml"
    search.main(["--scenario", "1", "--controller", "bsmc", "--trials", "3", "--seed", "3", "--require", "conv=off",
                 "--require", "rms<=0.02mrad", "--max-torque", "8000", "--storage", f"journal:{tmp_path / 'j.log'}",
                 "--export", str(out)])
    capsys.readouterr()
    exported = out if out.exists() else tmp_path / "g.infeasible.yaml"  # 3 trials may meet the bound or not
    recorded = load_gains(exported).tuned
    assert recorded["requirements_stated"] == ["conv=off", "rms<=2e-05"] and recorded["max_torque"] == 8000.0

    assert main(["--gains", str(exported)]) == 0
    cap = capsys.readouterr()
    assert "note:" not in cap.err  # the replay's conditions are the tuning's
    printed = printed_verdict(cap.out)
    rows = {(r["metric"], str(r["joint"])): r for r in recorded["requirements"]}
    assert set(printed) == set(rows)
    for key, r in rows.items():
        p = printed[key]
        assert p["verdict"] == r["verdict"], key
        for field in ("value", "baseline", "bound"):
            assert close(p[field], r[field]), (key, field, p[field], r[field])
    assert math.isnan(printed["conv", "1"]["bound"]) and printed["rms", "1"]["bound"] == pytest.approx(2e-5)
    assert printed["peak", "3"]["bound"] == 8000.0
    bad = sum(r["verdict"] == "violated" for r in rows.values())
    assert (f"{bad} requirement(s) violated" if bad else "every requirement met") in cap.out
    assert "1 ms replay, ode" in cap.out and "solver: ode," in cap.out


HEAVY = DeltaParams(m_load=0.5, L1=0.32)  # a payload and a longer arm: still a valid, reachable robot


def test_the_yaml_model_round_trips_and_is_the_plant_of_the_replay(tmp_path, capsys, closed_loop):
    assert HEAVY != DeltaParams()
    path = GainsFile("pd", get_controller("pd").default_gains(), {}, HEAVY).write(tmp_path / "g.yaml")
    assert load_gains(path).model == HEAVY

    csv = tmp_path / "run.csv"
    assert main(["--gains", str(path), "--duration", "1.5", "--dt", "0.01", "--csv", str(csv)]) == 0
    out = capsys.readouterr().out
    replay = pd.read_csv(csv)
    direct = closed_loop("pd", params=HEAVY).run(None, 1, duration=1.5, dt=0.01)
    paper = closed_loop("pd").run(None, 1, duration=1.5, dt=0.01)
    cols = ["theta1", "theta2", "theta3"]
    np.testing.assert_allclose(replay[cols], direct.to_pandas()[cols], rtol=0, atol=1e-9)
    assert np.abs(replay[cols].to_numpy() - paper.to_pandas()[cols].to_numpy()).max() > 1e-4
    # the verdict's replays run on the same plant: its ISE is the heavy robot's
    ise = printed_verdict(out)["ise", "all"]["value"]
    heavy_ise = float(direct.metrics()["ise"].sum())
    assert ise == pytest.approx(heavy_ise, rel=PRINTED_REL)
    assert ise != pytest.approx(float(paper.metrics()["ise"].sum()), rel=1e-2)


@pytest.mark.parametrize("recorded, runs", [("ode", "ode"), (None, "reduced")], ids=["ode", "older-file"])
def test_the_replay_uses_the_yaml_formulation(recorded, runs, tmp_path, capsys):
    tuned = {"scenarios": [1]} | ({"formulation": recorded} if recorded else {})
    path = GainsFile("pd", get_controller("pd").default_gains(), tuned).write(tmp_path / "g.yaml")
    assert main(["--gains", str(path), "--duration", "1.5", "--dt", "0.01"]) == 0
    cap = capsys.readouterr()
    assert f"solver: {runs}," in cap.out and f"1 ms replay, {runs})" in cap.out
    assert "note:" not in cap.err


def test_an_explicit_flag_wins_over_the_yaml_and_says_so_in_one_note(tmp_path, capsys, closed_loop):
    tuned = {"scenarios": [1], "formulation": "ode", "requirements_stated": ["rms<=0.0005"], "max_torque": 495.0}
    path = GainsFile("pd", get_controller("pd").default_gains(), tuned, HEAVY).write(tmp_path / "g.yaml")
    paper = tmp_path / "paper.yaml"
    DeltaParams().to_yaml(paper)
    assert main(["--gains", str(path), "--duration", "1.5", "--dt", "0.01", "--params", str(paper),
                 "--formulation", "reduced", "--require", "rms<=2mrad", "--max-torque", "600"]) == 0
    cap = capsys.readouterr()
    notes = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(notes) == 1 and notes[0].startswith("note: "), cap.err
    for phrase in (f"plant --params {paper} (tuned: L1=0.32, I_ly=", "m_load=0.5)", "formulation reduced (tuned: ode)",
                   "requirements rms<=0.002 (tuned: rms<=0.0005)", "max torque 600 N m (tuned: 495 N m)"):
        assert phrase in notes[0]
    assert "solver: reduced," in cap.out
    rows = printed_verdict(cap.out)
    assert rows["rms", "2"]["bound"] == pytest.approx(2e-3) and rows["peak", "1"]["bound"] == 600.0
    paper_ise = float(closed_loop("pd").run(None, 1, duration=1.5, dt=0.01).metrics()["ise"].sum())
    assert rows["ise", "all"]["value"] == pytest.approx(paper_ise, rel=PRINTED_REL)  # the --params plant ran


def test_bad_recorded_conditions_exit_2_naming_the_field(tmp_path, capsys):
    path = GainsFile("pd", get_controller("pd").default_gains(), {"formulation": "euler"}).write(tmp_path / "g.yaml")
    assert run_cli(main, ["--gains", str(path), "--csv", str(tmp_path / "run.csv")]) == 2
    err = capsys.readouterr().err
    assert "tuned.formulation" in err and "euler" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run.csv").exists()
