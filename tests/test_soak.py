"""Faults the whole command survives: a full disk at any point of the journal's growth, and a SIGKILL at any point
of a 2-worker run (of the whole process group, or of the command alone, whose workers must then exit by
themselves), each followed by the checks the issue asks for. Bounded: a few seeded rounds of cheap trials.

A hang is caught by a generous guard (the command is killed and the test fails with the round's seed), never by a
timing assertion: `--grace 600` makes any wait for a dead worker's heartbeat end at the guard instead.
"""

import json
import os
import random
import re
import select
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import optuna
import pytest
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState

from tuning.storage import open_storage

optuna.logging.set_verbosity(optuna.logging.ERROR)
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux: fork, /proc, PDEATHSIG, rlimit")

STUDY = "soak"
GUARD = 180.0  # s: a command still running after this hangs (a generous bound, not a speed bound)
BAR = re.compile(r"(\d+)/(\d+) \[")  # tqdm's "3/6 [00:01<...]"
BAR_UPDATE = re.compile(r"\r?[^\r\n]*?\d+%\|[^\r\n]*?trial/s[^\]\r\n]*\]")


def args(journal, export, *extra, trials=4):
    """One cheap 2-worker run: pd, scenario 1, 2 s trajectories, a fixed seed."""
    return ["--scenario", "1", "--controller", "pd", "--duration", "2", "--workers", "2", "--seed", "3",
            "--study", STUDY, "--storage", f"journal:{journal}", "--export", str(export), "--no-summary",
            *(extra or ("--trials", str(trials)))]


def stock_trials(journal) -> list[optuna.trial.FrozenTrial]:
    """The study as stock Optuna reads it (no tool code); [] when the study was never created."""
    storage = JournalStorage(JournalFileBackend(str(journal)))
    if STUDY not in optuna.get_all_study_names(storage):
        return []
    return optuna.load_study(study_name=STUDY, storage=storage).get_trials(deepcopy=False)


def lines_of(err: str) -> list[str]:
    """stderr without the progress bar's updates (tqdm redraws with \\r; a line printed while the bar is open
    follows its last update on the same line)."""
    return [ln.strip() for ln in BAR_UPDATE.sub("\n", err).splitlines() if ln.strip()]


def gone(pid: int) -> bool:
    """The process has exited (a zombie counts: it runs no more)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


# ------------------------------------------------------------------ the command, started from a warm interpreter

# The command's own code path (run_cli(tuning.search.main), then the exit the module's __main__ does), forked from
# an interpreter that has imported it once: a round then costs its trials, not an interpreter start and 0.9 s of
# imports. Each command gets its own session (process group), working folder, stdout/stderr files, environment
# additions and optional file-size limit (SIGXFSZ ignored: a write fails with EFBIG), as `preexec_fn` would.
ZYGOTE = textwrap.dedent("""
    import atexit, json, os, resource, signal, sys
    import tuning.search
    from tuning.cli import run_cli

    def relay(path):
        # the command's output through a pipe to a process without the limit: the limit is the command's files'
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(w)
            with open(path, "wb") as f:
                while block := os.read(r, 65536):
                    f.write(block)
            os._exit(0)
        os.close(r)
        return w, pid

    def child(req):
        os.setsid()
        os.chdir(req["cwd"])
        os.environ.update(req["env"])
        os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
        relays = []
        for fd, path in ((1, req["out"]), (2, req["err"])):
            w, pid = relay(path)
            os.dup2(w, fd)
            os.close(w)
            relays.append(pid)
        with open("relays.json", "w") as f:  # not the command's workers
            json.dump(relays, f)
        if req["fsize"] is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (req["fsize"], req["fsize"]))
        sys.argv = ["tuning.search", *req["argv"]]
        rc = 1
        try:
            rc = run_cli(tuning.search.main, req["argv"])
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        finally:
            atexit._run_exitfuncs()
            sys.stdout.flush()
            sys.stderr.flush()
            os.close(1)
            os.close(2)
            for pid in relays:  # the output is in its files when the command is reported ended
                os.waitpid(pid, 0)
            os._exit(rc)

    # warm: the integrators of the rounds' problem built (or loaded from the JIT cache) here, once; a forked
    # command finds them in its shared-loop cache and builds nothing (CasADi writes its generated C source, about
    # 190 kB, and links a shared object on every build, cache or not: under a limit of a few kB those files,
    # not the journal, would fail first)
    warm = json.loads(sys.stdin.readline())
    if warm:
        cfg = tuning.search.config_from_args(tuning.search.build_parser().parse_args(warm))
        obj = cfg.problem.objective()
        obj.baseline()
        obj.prepare()
    print(json.dumps({"ready": os.getpid()}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if req["op"] == "run":
            pid = os.fork()
            if pid == 0:
                child(req)
            print(json.dumps({"pid": pid}), flush=True)
        else:
            _, status = os.waitpid(req["pid"], 0)
            print(json.dumps({"rc": os.waitstatus_to_exitcode(status)}), flush=True)
""")


class Command:
    def __init__(self, pid: int, folder: Path) -> None:
        self.pid, self.folder = pid, folder

    @property
    def relays(self) -> set[int]:
        try:
            return set(json.loads((self.folder / "relays.json").read_text()))
        except (FileNotFoundError, ValueError):  # not written yet: the command has no workers yet either
            return set()

    @property
    def out(self) -> str:
        return (self.folder / "out.txt").read_text()

    @property
    def err(self) -> str:
        return (self.folder / "err.txt").read_text()


class Zygote:
    def __init__(self, env: dict, cwd: Path, warm: list[str]) -> None:
        self.p = subprocess.Popen([sys.executable, "-c", ZYGOTE], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True, env=env, cwd=cwd, start_new_session=True)
        self.p.stdin.write(json.dumps(warm) + "\n")
        self.p.stdin.flush()
        if self._read(300) is None:
            pytest.fail("the warm interpreter did not start")

    def _read(self, timeout: float) -> dict | None:
        ready, _, _ = select.select([self.p.stdout], [], [], timeout)
        if not ready:
            return None
        line = self.p.stdout.readline()
        if not line:
            pytest.fail("the warm interpreter died")
        return json.loads(line)

    def _ask(self, req: dict, timeout: float) -> dict | None:
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        return self._read(timeout)

    def start(self, argv, folder: Path, fsize: int | None = None, env: dict | None = None) -> Command:
        folder.mkdir(parents=True, exist_ok=True)
        for name in ("out.txt", "err.txt"):
            (folder / name).write_text("")
        r = self._ask({"op": "run", "argv": list(argv), "cwd": str(folder), "out": str(folder / "out.txt"),
                       "err": str(folder / "err.txt"), "fsize": fsize, "env": env or {}}, 60)
        return Command(r["pid"], folder)

    def wait(self, cmd: Command, what: str) -> int:
        r = self._ask({"op": "wait", "pid": cmd.pid}, GUARD)
        if r is None:  # hung: kill it with its workers, collect it, and say where
            with_group(cmd.pid, signal.SIGKILL)
            self._read(60)
            pytest.fail(f"{what}: still running after {GUARD:g} s (killed); stderr:\n{lines_of(cmd.err)[-20:]}")
        return r["rc"]

    def close(self) -> None:
        self.p.stdin.close()
        try:
            self.p.wait(30)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


def with_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        pass


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    """One warm interpreter for the module's commands, in the environment `cli_env` gives a subprocess (a
    fixture of each test, so rebuilt here)."""
    from conftest import ROOT

    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    env.pop("DELTA_STORAGE", None)
    z = Zygote(env, tmp_path_factory.mktemp("zygote"), args("unused.log", "unused.yaml"))
    yield z
    z.close()


# ------------------------------------------------------------------ disk full

def full_run_profile(zygote, folder: Path, trials: int = 4) -> tuple[bytes, Command]:
    """A run without a limit: the journal it writes (its records' ends say where creation, baseline and trials
    lie) and the command."""
    journal = folder / "soak-journal.log"
    cmd = zygote.start(args(journal, folder / "g.yaml", trials=trials), folder)
    rc = zygote.wait(cmd, "the unlimited run")
    assert rc == 0, cmd.err
    return journal.read_bytes(), cmd


def record_ends(data: bytes) -> list[int]:
    ends, pos = [], 0
    for line in data.split(b"\n")[:-1]:
        pos += len(line) + 1
        ends.append(pos)
    return ends


def test_disk_full_at_every_stage_of_the_journal(tmp_path, zygote):
    """Under RLIMIT_FSIZE at sizes spread over the journal's growth (inside the study's creation record, inside its
    baseline, among the trials, at the last records): exit 1 with one error line naming the storage; every line
    of the journal parses and stock Optuna reads it (after the tool's repair on open); no trial is counted (the
    progress bar) that the journal does not hold as finished; the previous YAML is byte for byte the same and no
    temporary file is left. The integrators are built before the limit (the warm interpreter, see ZYGOTE), so the
    compiler's files are not what hits it."""
    data, _ = full_run_profile(zygote, tmp_path / "full")
    ends = record_ends(data)
    size = len(data)
    previous = (tmp_path / "full" / "g.yaml").read_bytes()
    sizes = [ends[0] // 2,  # inside CREATE_STUDY
             (ends[1] + ends[2]) // 2,  # the baseline enqueued, inside its config record
             size * 3 // 10, size * 6 // 10, size * 9 // 10,  # among the trials
             size - (ends[-1] - ends[-2]) // 2 - 200]  # the last trials
    outcomes = {}
    for n in sizes:
        folder = tmp_path / f"limit{n}"
        folder.mkdir()
        journal, export = folder / "soak-journal.log", folder / "g.yaml"
        export.write_bytes(previous)
        cmd = zygote.start(args(journal, export, trials=4), folder, fsize=n)
        rc = zygote.wait(cmd, f"the run under a {n}-byte limit")
        lines = lines_of(cmd.err)
        outcomes[n] = (rc, lines)
        assert rc == 1, (n, cmd.err)
        assert len(lines) == 1 and lines[0].startswith("error:"), (n, lines)
        assert "soak-journal.log" in lines[0], (n, lines[0])  # names the storage
        open_storage(f"journal:{journal}")  # the tool's repair on open (a torn tail, if any, is cut)
        raw = journal.read_bytes()
        assert raw == b"" or raw.endswith(b"\n"), n
        for line in raw.split(b"\n")[:-1]:
            json.loads(line)
        ts = stock_trials(journal)
        finished = [t for t in ts if t.state in (TrialState.COMPLETE, TrialState.FAIL)]
        assert all(t.values is not None for t in ts if t.state == TrialState.COMPLETE), n
        counted = [int(m.group(1)) for m in BAR.finditer(cmd.err)]
        assert max(counted, default=0) <= len(finished), (n, counted, [(t.number, t.state) for t in ts])
        assert export.read_bytes() == previous, n
        assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) == [], n
    print("disk full:", {n: rc for n, (rc, _) in outcomes.items()}, "journal of the full run:", size)


def test_disk_full_in_the_export_leaves_the_previous_yaml(tmp_path, zygote):
    """The export is the write that fails: a study whose journal is smaller than its YAML (one trial, written with
    stock Optuna), exported with `--trials 0` under a limit the journal's last records fit in but the YAML does
    not (RLIMIT_FSIZE bounds each file, so only a YAML larger than the journal can be what fails). Exit 1 with one
    line naming the export, the previous YAML byte for byte, no temporary file."""
    from controllers import get_controller
    from tuning.space import gains_to_params

    folder = tmp_path / ("d" * 200) / ("e" * 200) / ("f" * 200)  # the storage's path: in the YAML, not the journal
    folder.mkdir(parents=True)
    journal, export = folder / "soak-journal.log", tmp_path / "g.yaml"
    params = gains_to_params("pd", get_controller("pd").default_gains())
    study = optuna.create_study(study_name=STUDY, storage=JournalStorage(JournalFileBackend(str(journal))))
    study.add_trial(optuna.trial.create_trial(
        params=params, distributions={k: optuna.distributions.FloatDistribution(1.0, 1e4, log=True) for k in params},
        value=0.07, user_attrs={"value_s1": 0.07, "baseline": True, "conv_s1": [0.3] * 3, "rms_s1": [1e-4] * 3}))
    argv = args(journal, export, "--trials", "0")
    cmd = zygote.start(argv, tmp_path / "first")
    assert zygote.wait(cmd, "the first export") == 0, cmd.err
    previous = export.read_bytes()
    grown = journal.stat().st_size
    limit = grown + 400  # room for the export run's own records (two study attributes, about 300 bytes)
    assert limit < len(previous), (limit, len(previous))
    cmd = zygote.start(argv, tmp_path / "second", fsize=limit)
    rc = zygote.wait(cmd, "the export under a limit")
    lines = lines_of(cmd.err)
    assert journal.stat().st_size > grown  # the journal did grow: the export is what failed
    assert rc == 1 and len(lines) == 1 and lines[0].startswith("error:"), lines
    assert "g.yaml" in lines[0], lines[0]  # names the export
    assert export.read_bytes() == previous
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".g.yaml")] == []


# ------------------------------------------------------------------ kill anywhere

ROUNDS = 20
TOTAL = 6
PROFILE_TRIALS = 3  # the profile's run, and the killed run of the export phase, which must reach its end
ENDLESS = 1000  # the other killed runs: trials left whenever they are killed (a worker that outlives its
# command would go on with them, and the check that the workers exit would catch it)
PHASES = ("creation", "baseline", "trials", "export")


def kill_at(journal: Path, cmd: Command, threshold: int, export: Path | None = None) -> int | None:
    """Poll the journal's size (and, given `export`, whether the export's temporary file exists yet); the command's
    children once the journal reaches `threshold` or the export is being written (the kill follows at once), None
    when the command ended first."""
    while not gone(cmd.pid):
        try:
            if journal.stat().st_size >= threshold:
                return [c for c in children(cmd.pid) if c not in cmd.relays]
        except FileNotFoundError:
            pass
        if export is not None and any(export.parent.glob(f".{export.name}.*.tmp")):
            return [c for c in children(cmd.pid) if c not in cmd.relays]
        time.sleep(0.0005)
    return None


def test_kill_anywhere_then_total(tmp_path, zygote):
    """ROUNDS seeded rounds: SIGKILL a 2-worker run when its journal reaches a size chosen in one of its phases
    (creation, baseline, trials, export), its whole process group or the command alone; then `--total 6` on the
    same journal with --grace 600. Each round: the workers of a killed command exit by themselves; stock Optuna
    reads the journal; every trial RUNNING at the kill was a dead process's and is reaped by the --total run
    at once (the reason says so; a wait for --grace would end at the guard); no trial is left RUNNING; the
    study holds exactly 6 trials and the baseline once."""
    data, _ = full_run_profile(zygote, tmp_path / "profile", trials=PROFILE_TRIALS)
    ends, size = record_ends(data), len(data)
    first_trial_done = next(e for e, line in zip(ends, data.split(b"\n")) if b'"op_code":6' in line
                            and b'"state":1' in line)
    host = socket.gethostname()
    log, failures = [], []
    for seed in range(ROUNDS):
        rng = random.Random(seed)
        phase = PHASES[seed % len(PHASES)]
        threshold = {"creation": lambda: rng.randint(1, ends[2]),
                     "baseline": lambda: rng.randint(ends[2], first_trial_done),
                     "trials": lambda: rng.randint(first_trial_done, size - 400),
                     # the last records, or the export's own write, whichever comes first: never past the end, so
                     # that every round kills (a run's journal can end some bytes short of the profile's)
                     "export": lambda: rng.randint(size - 400, size - 150)}[phase]()
        group = (seed // len(PHASES)) % 2 == 0  # each phase with both kinds of kill
        where = f"seed {seed} ({phase}, at {threshold} of {size} B, kill {'the group' if group else 'the command'})"
        try:
            running = one_round(zygote, tmp_path / f"round{seed}", threshold, group, host, where,
                                PROFILE_TRIALS if phase == "export" else ENDLESS)
        except AssertionError as exc:
            failures.append(f"{where}: {exc}".splitlines()[0][:600])
            continue
        log.append((seed, phase, threshold, "group" if group else "parent", running))
    print(f"kill anywhere: {len(log)}/{ROUNDS} rounds survived; journal {size} B; (seed, phase, at, kill, RUNNING "
          f"at the kill): {log}")
    assert not failures, "\n".join(failures)


def one_round(zygote, folder: Path, threshold: int, group: bool, host: str, where: str, trials: int) -> int:
    """One kill and its --total; returns how many trials were RUNNING at the kill."""
    journal, export = folder / "soak-journal.log", folder / "g.yaml"
    cmd = zygote.start(args(journal, export, trials=trials), folder)
    workers = kill_at(journal, cmd, threshold, export if trials != ENDLESS else None)
    if workers is not None:
        (with_group if group else os.kill)(cmd.pid, signal.SIGKILL)
    zygote.wait(cmd, f"{where}: the killed run")
    assert workers is not None, "the command ended before the kill: a round that kills nothing proves nothing"
    if workers is not None and not group:  # the command alone: its workers must go by themselves
        deadline = time.monotonic() + GUARD
        while not all(gone(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.01)
        alive = [w for w in workers if not gone(w)]
        for w in alive:
            os.kill(w, signal.SIGKILL)
        assert not alive, f"workers {alive} outlived their command by {GUARD:g} s"
    at_kill = stock_trials(journal) if journal.exists() else []
    running = {t.number: t.user_attrs.get("pid") for t in at_kill if t.state == TrialState.RUNNING}

    top = zygote.start(args(journal, export, "--total", str(TOTAL), "--grace", "600"), folder / "total")
    rc = zygote.wait(top, f"{where}: --total")
    out, err = top.out, top.err
    assert rc == 0 or "no trial meets the requirements" in out, (rc, lines_of(err))
    assert not [ln for ln in lines_of(err) if ln.startswith(("error", "internal error", "Traceback"))], lines_of(err)
    ts = stock_trials(journal)
    assert len(ts) == TOTAL, f"{len(ts)} trials, not {TOTAL}: {[(t.number, t.state.name) for t in ts]}"
    assert not [t.number for t in ts if t.state in (TrialState.RUNNING, TrialState.WAITING)], \
        f"left RUNNING or WAITING: {[(t.number, t.state.name, t.user_attrs) for t in ts if not t.state.is_finished()]}"
    assert sum(bool(t.user_attrs.get("baseline")) for t in ts) == 1, "the baseline not once"
    for number, pid in running.items():
        t = ts[number]
        assert t.state == TrialState.FAIL, f"trial {number} RUNNING at the kill is {t.state.name}"
        assert t.user_attrs.get("fail_reason") == f"its worker exited: process {pid} on {host} is gone", \
            f"trial {number}: {t.user_attrs}"
    return len(running)
