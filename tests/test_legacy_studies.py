"""Studies written by an earlier version of the tool resume: tests/data/journal_2026-12-17.log was written by the
code of 2026-12-17 (commit c6da2be), by these three commands, each with `--storage journal:<that file>
--export <somewhere> --no-summary`:

    python -m tuning.search --scenario 1 --controller pd --trials 3 --seed 1
    python -m tuning.search --scenario 1 2 --controller bsp --trials 2 --seed 2 --require 'rms<=0.5mrad' --robust 2
    python -m tuning.search --scenario 2 --controller pd --trials 2 --disturbance random --seed 4 --tau-max 900 \\
        --max-torque 800 --effort-weight 0.1

The same commands today find the same studies by their default names, are accepted as the same objective (the
stored config), and add their trials."""

import shutil
from pathlib import Path

import optuna
import pytest

from tuning.search import main
from tuning.storage import open_storage

DATA = Path(__file__).parent / "data" / "journal_2026-12-17.log"
COMMANDS = {
    "pd-s1-ise": (3, 0, ["--scenario", "1", "--controller", "pd", "--seed", "1"]),
    # the bsp study meets no requirement set (rms <= 0.5 mrad is beyond its reach): exit 1, as it did then
    "bsp-s1-2-ise-robust2-req0969d9": (2, 1, ["--scenario", "1", "2", "--controller", "bsp", "--seed", "2", "--require",
                                              "rms<=0.5mrad", "--robust", "2"]),
    "pd-s2-ise-w0.1-max800-tau_max900.0-random4": (2, 0, ["--scenario", "2", "--controller", "pd", "--disturbance",
                                                       "random", "--seed", "4", "--tau-max", "900", "--max-torque",
                                                       "800", "--effort-weight", "0.1"]),
}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_a_study_of_the_earlier_version_resumes(tmp_path, capsys, name):
    log = tmp_path / "old.log"
    shutil.copyfile(DATA, log)
    n, expected_rc, args = COMMANDS[name]
    url = f"journal:{log}"
    assert len(optuna.load_study(study_name=name, storage=open_storage(url)).trials) == n
    rc = main([*args, "--trials", "1", "--storage", url, "--export", str(tmp_path / "g.yaml"), "--no-summary"])
    out = capsys.readouterr().out
    assert rc == expected_rc and f"study {name!r}" in out, out  # the default name found the old study
    study = optuna.load_study(study_name=name, storage=open_storage(url))
    assert len(study.trials) == n + 1  # accepted as the same objective, one trial added, no second baseline
    assert sum(bool(t.user_attrs.get("baseline")) for t in study.trials) == 1
    assert sorted(optuna.get_all_study_names(open_storage(url))) == sorted(COMMANDS)  # no new study
