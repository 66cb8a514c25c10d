"""A failure at run time (a solver that fails, a full disk) exits 1 with one line naming the error, no traceback,
and leaves no half-written file: each command called in-process through tuning.cli.run_cli, the failure provoked
by a monkeypatch."""

import os
from pathlib import Path

import optuna
import pytest
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend

from controllers import CONTROLLERS
from controllers.closed_loop import ClosedLoop, SimulationError
from studies import compare, paper, robust, simulate
from tuning import recover
from tuning.cli import run_cli

SOLVER_SAID = "pd in scenario 1 from home: integrator failed (IDA_CONV_FAIL, provoked by the test)"


@pytest.fixture
def failing_solver(monkeypatch):
    def run(self, *a, **kw):
        raise SimulationError(SOLVER_SAID)

    monkeypatch.setattr(ClosedLoop, "run", run)


@pytest.fixture
def full_disk(monkeypatch):
    """full_disk(suffix): the fsync of a file whose name ends with suffix fails with ENOSPC, as on a full disk
    (after the bytes went to the page cache: the real atomic writer runs and must clean up after itself)."""
    real = os.fsync

    def arm(suffix: str) -> None:
        def fsync(fd: int) -> None:
            if os.readlink(f"/proc/self/fd/{fd}").endswith(suffix):
                raise OSError(28, "No space left on device")
            real(fd)

        monkeypatch.setattr(os, "fsync", fsync)

    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc/self/fd to tell which file is being synced")
    return arm


def one_error_line(err: str, *progress: str) -> str:
    """The only stderr line besides the command's own progress lines (named by the test)."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and ln not in progress]
    assert len(lines) == 1, err
    return lines[0]


def test_simulate_solver_failure(tmp_path, capsys, failing_solver):
    csv = tmp_path / "run.csv"
    rc = run_cli(simulate.main, ["--controller", "pd", "--duration", "0.2", "--csv", str(csv)])
    assert rc == 1
    assert one_error_line(capsys.readouterr().err) == f"error: {SOLVER_SAID}"
    assert list(tmp_path.iterdir()) == []


def test_simulate_full_disk_on_the_csv(tmp_path, capsys, full_disk):
    full_disk(".tmp")
    csv = tmp_path / "run.csv"
    rc = run_cli(simulate.main, ["--controller", "pd", "--duration", "0.2", "--dt", "0.01", "--csv", str(csv)])
    assert rc == 1
    assert one_error_line(capsys.readouterr().err) == "error: OSError: [Errno 28] No space left on device"
    assert list(tmp_path.iterdir()) == []  # neither run.csv nor its temporary file


def test_compare_full_disk_on_the_first_table(tmp_path, capsys, full_disk):
    full_disk(".tmp")
    out = tmp_path / "out"
    rc = run_cli(compare.main, ["--controllers", "pd", "--scenarios", "1", "--duration", "0.2", "--out", str(out)])
    assert rc == 1
    assert one_error_line(capsys.readouterr().err) == "error: OSError: [Errno 28] No space left on device"
    assert list(out.iterdir()) == []


def test_robust_solver_failure(tmp_path, capsys, failing_solver, monkeypatch):
    monkeypatch.setattr(robust, "tqdm", lambda it, **kw: it)  # its bar is not what is tested
    out = tmp_path / "out"
    rc = run_cli(robust.main, ["--controller", "pd", "--scenario", "1", "--samples", "1", "--duration", "0.2",
                               "--out", str(out)])
    assert rc == 1
    assert one_error_line(capsys.readouterr().err) == f"error: {SOLVER_SAID}"
    assert not out.exists()


def test_paper_solver_failure(tmp_path, capsys, failing_solver):
    out = tmp_path / "out"
    rc = run_cli(paper.main, ["--out", str(out), "--duration", "0.2"])
    assert rc == 1
    err = capsys.readouterr().err
    progress = f"simulating {len(CONTROLLERS)} controllers x 2 scenarios ..."  # paper's own line, before the runs
    assert one_error_line(err, progress) == f"error: {SOLVER_SAID}"
    assert list(out.iterdir()) == []  # the folder is made first; no figure in it


def test_recover_full_disk_keeps_the_journal_as_it_was(tmp_path, capsys, full_disk):
    log = tmp_path / "j.log"
    study = optuna.create_study(storage=JournalStorage(JournalFileBackend(str(log))), study_name="s")
    study.optimize(lambda t: t.suggest_float("x", 0.0, 1.0), n_trials=2)
    with open(log, "ab") as f:
        f.write(b'{"op_code": 5, "worker_id": "torn')  # a record cut off mid-write
    before = log.read_bytes()
    full_disk(".recover")  # the recovered copy, before it replaces the journal
    rc = run_cli(recover.main, [str(log)])
    assert rc == 1
    assert one_error_line(capsys.readouterr().err) == "error: OSError: [Errno 28] No space left on device"
    assert log.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".recover")]
