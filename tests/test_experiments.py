"""studies.experiments: each experiment runs at tiny sizes and prints its table (no timing is asserted)."""

import subprocess
import sys

import pytest

from studies.experiments import EXPERIMENTS, main, selected
from tuning.cli import run_cli

MARKERS = {  # a column or row each table must print
    "jit-flags": ("JIT -O1 (project default)", "interpreted (no JIT)", "build median [s]", "run median [ms]"),
    "idas-options": ("default (project options)", "newton_scheme gmres", "median [ms]", "ratio"),
    "batching": ('integrator.map(8, "thread", 2)', "Python loop of 8 calls", "median [ms per run]"),
    "dense-output": ("the code it replaced", "mapped once per grid size", "output stage median [ms]"),
    "journal": ("stock Optuna", "open_storage('journal:PATH')", "trials/s median", "2 workers against 1"),
    "coupling": ("mu_1 x2", "ise_2 change [%]", "peak_3 change [%]", "the changed joint's own ISE moved"),
    "identify": ("viscous1", "2-sigma covers [%]", "worst |error| [%]", "held-out circle log"),
    "default-gains": ("Kp = 600, Kd = 100", "c1 = (25, 10, 10), c2 = (25, 20, 20)", "max |t - paper| [s]"),
}


def test_every_experiment_has_a_smoke_test():
    assert set(MARKERS) == set(EXPERIMENTS)


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_experiment_prints_its_table(name, capsys):
    extra = ["--trials", "4", "--two-workers"] if name == "journal" else []
    assert run_cli(main, [name, "--quick", "--repeat", "1", *extra]) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    assert first.startswith(f"studies.experiments {name}: JIT ")  # the header names the JIT state
    assert f"\n{name}: " in out  # the table's title
    for marker in MARKERS[name]:
        assert marker in out, marker
    assert "failed: the default failed" not in out


def test_all_expands_in_order_once():
    assert selected(["all"]) == list(EXPERIMENTS)
    assert selected(["journal", "all"])[0] == "journal"
    assert len(selected(["journal", "all"])) == len(EXPERIMENTS)


def test_unknown_experiment_is_refused_in_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        run_cli(main, ["nope"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "invalid choice: 'nope'" in err


def test_bad_counts_exit_2(capsys):
    assert run_cli(main, ["batching", "--repeat", "0"]) == 2
    assert run_cli(main, ["journal", "--trials", "1"]) == 2
    assert "--trials" in capsys.readouterr().err


def test_module_command_exits_2_in_one_line(cli_env):
    """`python -m studies.experiments` (the package's __main__) maps bad input to exit 2 and one line."""
    r = subprocess.run([sys.executable, "-m", "studies.experiments", "batching", "--repeat", "0"], capture_output=True,
                       text=True, env=cli_env, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == "error: --repeat: expected at least 1, got 0"
    assert r.stdout == ""
