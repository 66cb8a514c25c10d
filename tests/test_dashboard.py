"""optuna-dashboard, a client users open on a study, shows the tool's feasibility and best trial.

optuna-dashboard 0.21 reads a trial's constraints only from the system attribute `constraints`
(a list), not from the `constraints:<key>` attributes `Trial.set_constraint` writes, and its
best-trial card comes from `storage.get_best_trial()`, which ignores constraints. The tool therefore
also writes the list and records its best feasible trial as the study attribute
`best_feasible_trial`. This test starts the real dashboard on loopback against a journal file the
tool wrote and reads `/api/studies/<id>` as the dashboard's front end does.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("optuna_dashboard", reason="optuna-dashboard is not installed (pip install -e '.[test]')")

import optuna  # noqa: E402
from oracles import best_feasible, complete, is_feasible  # noqa: E402

STUDY = "dash"
HOST = "127.0.0.1"
# scenario 2, 30 trials, seed 1: about 8 of the 30 complete trials meet it, the rest do not
REQUIRE = "rms<=1mrad"
DEADLINE = 30.0  # s for the dashboard to answer


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def dashboard_command(log: Path, port: int) -> list[str]:
    args = [str(log), "--storage-class", "JournalFileStorage", "--host", HOST, "--port", str(port),
            "--server", "wsgiref", "--quiet"]
    script = Path(sys.executable).with_name("optuna-dashboard")  # the console script of this environment
    if script.is_file():
        return [str(script), *args]
    # optuna-dashboard has no __main__; its console script calls this
    code = "import sys; from optuna_dashboard._cli import main; sys.argv[0] = 'optuna-dashboard'; main()"
    return [sys.executable, "-c", code, *args]


# loopback only, whatever proxy the environment names
OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def get_json(port: int, path: str) -> dict:
    with OPENER.open(f"http://{HOST}:{port}{path}", timeout=10) as r:
        assert r.status == 200, (path, r.status)
        return json.loads(r.read())


def wait_until_up(proc: subprocess.Popen, port: int) -> dict:
    end = time.monotonic() + DEADLINE
    while True:
        if proc.poll() is not None:
            pytest.fail(f"optuna-dashboard exited with {proc.returncode}: {proc.stderr.read()}")
        try:
            return get_json(port, "/api/studies")
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            if time.monotonic() > end:
                pytest.fail(f"optuna-dashboard did not answer on {HOST}:{port} within {DEADLINE:g} s")
            time.sleep(0.2)


def test_dashboard_shows_tools_feasibility_and_best(tmp_path):
    from tuning.search import main

    log = tmp_path / "journal.log"
    rc = main(["--scenario", "2", "--trials", "30", "--seed", "1", "--storage", f"journal:{log}",
               "--study", STUDY, "--export", str(tmp_path / "g.yaml"), "--no-summary", "--require", REQUIRE])

    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(log)))
    study = optuna.load_study(study_name=STUDY, storage=storage)
    done = complete(study)
    # feasibility read from each trial's own constraint values (tests/oracles.py), not from the tool's helpers
    tool_feasible = {t.number: is_feasible(t) for t in done}
    assert any(tool_feasible.values()) and not all(tool_feasible.values()), \
        f"{REQUIRE!r} should leave both feasible and infeasible trials: {tool_feasible}"
    assert rc == 0  # a feasible trial exists, so the search succeeds
    best = best_feasible(done)
    assert best is not None

    port = free_port()
    proc = subprocess.Popen(dashboard_command(log, port), stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        listing = wait_until_up(proc, port)
        ids = [s["study_id"] for s in listing["study_summaries"] if s["study_name"] == STUDY]
        assert len(ids) == 1, listing
        detail = get_json(port, f"/api/studies/{ids[0]}")
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stderr.close()

    # per trial: the dashboard's `constraints` list, feasible when every value is <= 0
    shown = {t["number"]: t for t in detail["trials"] if t["state"] == "Complete"}
    assert shown.keys() == tool_feasible.keys()
    for number, t in shown.items():
        assert t["constraints"], f"trial {number}: the dashboard sees no constraints"
        assert all(c <= 0 for c in t["constraints"]) == tool_feasible[number], \
            f"trial {number}: dashboard {t['constraints']} vs tool feasible={tool_feasible[number]}"

    # the study attribute names the tool's best feasible trial
    attrs = {a["key"]: a["value"] for a in detail["user_attrs"]}
    assert "best_feasible_trial" in attrs, attrs.keys()
    assert json.loads(attrs["best_feasible_trial"]) == {"number": best.number, "value": best.value}

    # information only: the dashboard's own best-trial card (storage.get_best_trial(), blind to constraints)
    card = [t["number"] for t in detail["best_trials"]]
    print(f"dashboard best-trial card: {card} (feasible per tool: {[tool_feasible.get(n) for n in card]}); "
          f"tool's best feasible: {best.number}")
