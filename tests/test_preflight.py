"""The pre-flight check of every output place probes it (tuning.paths), since `os.access` says yes to root for places
root cannot write either: as root, /proc and /sys; as an ordinary user (a child under another uid), a folder owned by
root. An unwritable place is refused before any trial, exit 2, with one line naming the flag, and nothing is
created."""

import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from tuning.cli import run_cli

ROOT = Path(__file__).resolve().parents[1]
NOBODY = 65534
SYS_FILE = "/sys/kernel/uevent_seqnum"  # 0444, in a folder os.access calls writable for root; opening changes nothing
BASE = ["--scenario", "1", "--controller", "pd", "--trials", "2", "--no-summary"]
SEEDS = ["--seeds", "1", "--trials", "2", "--scenario", "1", "--controller", "pd"]

pytestmark = pytest.mark.skipif(not Path("/proc/self").is_dir() or not Path(SYS_FILE).is_file(),
                                reason="needs Linux's /proc and /sys")


class WorkStarted(Exception):
    """Raised by the stand-ins of the commands' work: the check came too late."""


def _started(*_a, **_kw):
    raise WorkStarted


def _commands():
    from studies import fair, seeds, simulate
    from tuning import recover, search

    return {"tuning.search": search.main, "studies.simulate": simulate.main, "studies.seeds": seeds.main,
            "studies.fair": fair.main, "tuning.recover": recover.main}


# (command, its arguments, what the one line of the error starts with)
UNWRITABLE = [
    ("tuning.search", [*BASE, "--export", "/proc/nope/g.yaml"], "--export: "),
    ("tuning.search", [*BASE, "--export", "/sys/nope/g.yaml"], "--export: "),
    ("tuning.search", [*BASE, "--export", SYS_FILE], "--export: "),  # exists, read-only even for root
    ("tuning.search", [*BASE, "--storage", "journal:/proc/nope/j.log"], "--storage: "),
    ("tuning.search", [*BASE, "--storage", "/sys/nope/j.log"], "--storage: "),
    ("tuning.search", [*BASE, "--storage", "journal:/proc/self/status"], "--storage: "),  # appendable, no lock beside
    ("tuning.search", [*BASE, "--storage", "journal:" + SYS_FILE], "--storage: "),
    ("tuning.search", [*BASE, "--storage", "sqlite:////proc/nope/s.db"], "--storage: "),
    ("studies.simulate", ["--csv", "/proc/nope/run.csv"], "--csv: "),
    ("studies.simulate", ["--plot", "/sys/nope/run.png"], "--plot: "),
    ("studies.seeds", [*SEEDS, "--out", "/proc/nope/out"], "--out: "),
    ("studies.seeds", [*SEEDS, "--csv", "/sys/nope/s.csv"], "--csv: "),
    ("studies.fair", ["--controllers", "pd", "--trials", "2", "--out", "/proc/nope/fair"], "--out: "),
    ("studies.fair", ["--controllers", "pd", "--trials", "2", "--storage", "journal:/sys/nope/f.log"], "--storage: "),
    ("tuning.recover", [SYS_FILE], SYS_FILE + ": "),
]


@pytest.mark.parametrize("command, args, starts", UNWRITABLE, ids=[f"{c} {a[-2] if len(a) > 1 else ''} {a[-1]}"
                                                                   for c, a, _ in UNWRITABLE])
def test_an_unwritable_place_is_refused_before_any_work(command, args, starts, tmp_path, monkeypatch, capsys):
    """Run in this process (as root on CI and in most containers, where os.access says yes to /proc and /sys), in an
    empty folder: exit 2, one line naming the flag, no work started and nothing created (no journal, no YAML)."""
    from studies import fair, seeds, simulate
    from tuning import search

    for owner, name in ((search, "execute"), (seeds, "run_search"), (fair, "run_search"), (simulate, "run_loop")):
        monkeypatch.setattr(owner, name, _started)
    monkeypatch.chdir(tmp_path)
    rc = run_cli(_commands()[command], args)
    err = capsys.readouterr().err
    assert rc == 2, err
    starts = (starts,) if isinstance(starts, str) else starts
    assert len(err.splitlines()) == 1 and err.startswith(tuple("error: " + s for s in starts)), err
    assert "WorkStarted" not in err
    assert list(tmp_path.iterdir()) == []  # the default journal and export folder (runs/) were not made either
    assert not Path("/proc/nope").exists() and not Path("/sys/nope").exists()


CHILD = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, {root!r})
    from tuning import search
    from tuning.cli import run_cli

    def started(*a, **kw):
        os._exit(99)  # a trial would start: the check came too late

    search.execute = started
    # the interpreter lives under /root (0700 here): it starts as root, then becomes the other user before any work
    os.setgroups([])
    os.setgid({uid})
    os.setuid({uid})
    sys.exit(run_cli(search.main, sys.argv[1:]))
""")


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0, reason="needs root to start a child as nobody")
def test_an_ordinary_user_is_refused_a_folder_owned_by_root(cli_env):
    """A child under uid 65534: a folder owned by root (0755, and a 0700 one it cannot even search) is refused for
    --export and --storage with exit 2 and one line, nothing created; a folder it may write passes the check (the
    child gets as far as the trials, exit 99), so the refusals are the probe's and not the child's setup."""
    # not under tmp_path: pytest's folders are 0700, and the child resolves relative paths through them (mkstemp and
    # the journal make them absolute)
    top = Path(tempfile.mkdtemp(prefix="delta-preflight-"))
    try:
        check_as_nobody(top, cli_env)
    finally:
        shutil.rmtree(top)


def check_as_nobody(top: Path, env: dict) -> None:
    place = top / "place"
    for folder, mode in ((top, 0o755), (place, 0o755), (place / "locked", 0o755), (place / "private", 0o700),
                         (place / "open", 0o777)):
        folder.mkdir(exist_ok=True)
        os.chmod(folder, mode)
    script = top / "child.py"
    script.write_text(CHILD.format(root=str(ROOT), uid=NOBODY))
    open_storage = ["--storage", "journal:open/j.log"]  # a place it may write, where the flag under test is not it
    cases = [
        ([*open_storage, "--export", "locked/g.yaml"], 2, "error: --export: cannot create locked/g.yaml"),
        ([*open_storage, "--export", "private/g.yaml"], 2, "error: --export: cannot write private/g.yaml"),
        (["--storage", "journal:locked/j.log", "--export", "open/g.yaml"], 2, "error: --storage: cannot create"),
        (["--storage", "journal:private/j.log", "--export", "open/g.yaml"], 2, "error: --storage: cannot write"),
        ([*open_storage, "--export", "open/g.yaml"], 99, ""),
    ]
    for args, rc, starts in cases:
        r = subprocess.run([sys.executable, str(script), *BASE, *args], capture_output=True, text=True, cwd=place,
                           env=env, timeout=300)
        assert r.returncode == rc, (args, r.stderr)
        if rc == 2:
            assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith(starts), (args, r.stderr)
        assert sorted(p.name for p in place.rglob("*")) == ["locked", "open", "private"], (args, r.stderr)
