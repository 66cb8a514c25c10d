"""Options that work the same everywhere: every simulating command takes the shared run options,
shows its defaults in --help, and a gains file names its own controller."""

import importlib
import os
import stat
import subprocess
import sys

import pandas as pd
import pytest
from checks import assert_png

from controllers import PDGains
from tuning.cli import run_cli
from tuning.gains_io import GainsFile

SHARED = ["--trajectory", "circle", "--start", "reference", "--tau-max", "200"]


def run(module, args, env, cwd):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=env, cwd=cwd,
                          timeout=600)


@pytest.mark.parametrize("module, args", [
    ("studies.simulate", ["--controller", "pd", "--scenario", "1", "--duration", "1.5"]),
    ("studies.compare", ["--controllers", "pd", "--scenarios", "1", "--duration", "1.5", "--out", "cmp"]),
    ("studies.robust", ["--controller", "pd", "--scenario", "2", "--samples", "2", "--duration", "1.5",
                        "--out", "rob"]),
    ("studies.fair", ["--controllers", "pd", "--scenarios", "1", "--trials", "3", "--seed", "1",
                      "--max-torque", "500", "--storage", "journal:fair.log", "--out", "fair"]),
])
def test_every_command_takes_the_shared_run_options(module, args, tmp_path, cli_env):
    r = run(module, [*args, *SHARED], cli_env, tmp_path)
    assert r.returncode == 0, r.stderr


def main_of(module: str):
    """The command's main(argv), to run it in this process (its exit code through tuning.cli.run_cli)."""
    return importlib.import_module(module).main


def test_the_options_change_the_run(tmp_path, capsys, monkeypatch):
    """Accepted is not enough: the circle from the reference tracks from t = 0, the figure eight from home
    starts 0.1 m off the path, and the drive limit shows in the applied torque."""
    monkeypatch.chdir(tmp_path)
    simulate = main_of("studies.simulate")
    base = ["--controller", "pd", "--scenario", "1", "--duration", "1.0"]
    assert run_cli(simulate, [*base, "--csv", "a.csv"]) == 0
    assert run_cli(simulate, [*base, *SHARED[:4], "--tau-max", "5", "--csv", "b.csv"]) == 0
    capsys.readouterr()
    a, b = pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv")
    assert abs(a.loc[0, "err1"]) > 1e-2 and abs(b.loc[0, "err1"]) < 1e-9
    assert b[["tau1", "tau2", "tau3"]].abs().to_numpy().max() <= 5.0 + 1e-12
    assert a[["tau1", "tau2", "tau3"]].abs().to_numpy().max() > 5.0


def help_text(module: str, capsys) -> str:
    """--help in this process (argparse exits 0), with the line wrapping taken out."""
    with pytest.raises(SystemExit) as exc:
        main_of(module)(["--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("module", ["tuning.search", "studies.simulate", "studies.compare", "studies.fair",
                                    "studies.robust", "studies.sensitivity"])
def test_help_shows_defaults(module, capsys):
    out = help_text(module, capsys)
    assert "(default: " in out
    assert "DRIVE_" not in out  # readable placeholders, not dest names


SEARCH_DEFAULTS = [("--trials", "240"), ("--controller", "bsmc"), ("--cost", "ise"), ("--workers", "1"),
                   ("--jobs", "2"),
                   ("--heartbeat", "2.0"), ("--grace", "10.0"), ("--formulation", "ode"), ("--effort-weight", "0.0"),
                   ("--disturbance-scale", "1.0")]


def search_help_defaults(out: str) -> dict[str, bool]:
    """flag -> whether its "(default: X)" follows it in the options part of the help."""
    found = {}
    for flag, default in SEARCH_DEFAULTS:
        i = out.index(flag + " ", out.index("options:"))
        found[flag] = f"(default: {default})" in out[i:i + 600]
    return found


def test_search_help_shows_every_default(capsys):
    found = search_help_defaults(help_text("tuning.search", capsys))
    assert all(found.values()), found


def test_search_help_through_python_m(tmp_path, cli_env):
    """The one `python -m tuning.search` run here: the real entry point prints the same help."""
    r = run("tuning.search", ["--help"], cli_env, tmp_path)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    found = search_help_defaults(" ".join(r.stdout.split()))
    assert all(found.values()), found


def test_simulate_takes_the_controller_from_the_gains_file(tmp_path, capsys):
    g = tmp_path / "pd.yaml"
    GainsFile("pd", PDGains(kp=(700.0,) * 3, kd=(90.0,) * 3), {"scenarios": [2], "trajectory": "figure8"}).write(g)
    assert run_cli(main_of("studies.simulate"), ["--gains", str(g), "--scenario", "1", "--duration", "1.5"]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("pd, scenario 1")
    assert "tuned on 2" in err and err.count("\n") == 1, err  # one line


def test_outputs_honour_the_umask(tmp_path, capsys, monkeypatch):
    """CSV, PNG, YAML and Markdown are written atomically through mkstemp (0600); they must end up with the
    mode a plain open() gives under the umask, 0644 under 022."""
    monkeypatch.chdir(tmp_path)
    old = os.umask(0o022)
    try:
        rc = run_cli(main_of("studies.simulate"), ["--controller", "pd", "--duration", "1.5", "--csv", "r.csv",
                                                   "--plot", "r.png"])
        GainsFile("pd", PDGains(), {}).write(tmp_path / "g.yaml")
    finally:
        os.umask(old)
    assert rc == 0, capsys.readouterr().err
    for name in ("r.csv", "r.png", "g.yaml"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name
    assert_png(tmp_path / "r.png")
    GainsFile("pd", PDGains(), {}).write(tmp_path / "h.yaml")  # under this process's own umask
    assert stat.S_IMODE((tmp_path / "h.yaml").stat().st_mode) == 0o666 & ~old


@pytest.mark.parametrize("module, args", [
    ("tuning.search", ["--scenario", "2", "--trials", "3", "--storage", "journal:j.log",
                       "--export", "/dev/null/nope/g.yaml"]),
    ("studies.simulate", ["--duration", "0.5", "--csv", "/dev/null/nope/r.csv"]),
    ("studies.simulate", ["--duration", "0.5", "--plot", "/dev/null/nope/r.png"]),
    ("studies.compare", ["--controllers", "pd", "--scenarios", "1", "--duration", "0.5", "--out", "/dev/null/nope"]),
    ("studies.fair", ["--controllers", "pd", "--scenarios", "1", "--trials", "3", "--storage", "journal:f.log",
                      "--out", "/dev/null/nope"]),
    ("studies.robust", ["--controller", "pd", "--samples", "1", "--duration", "0.5", "--out", "/dev/null/nope"]),
])
def test_unwritable_outputs_are_refused_before_any_work(module, args, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run_cli(main_of(module), args) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "/dev/null/nope" in err, out + err  # one line naming the path
    assert list(tmp_path.iterdir()) == []  # no storage, no trial, nothing written
