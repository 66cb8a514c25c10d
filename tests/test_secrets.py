"""No password in any output: a storage URL is shown only through `tuning.storage.display_url`.

- `display_url` masks the password as SQLAlchemy's `render_as_string(hide_password=True)` does, keeps the user,
  host, port and database, leaves URLs without credentials unchanged, masks URLs SQLAlchemy misreads or cannot
  parse by hand, and never raises; `url_without_password` (the client commands' form) and `hide_password` (a
  driver's message) likewise.
- `--storage` comes from $DELTA_STORAGE when the flag is not given (the flag wins); every command that takes
  --storage says so in its --help; `tune()` never reads the variable.
- Against a real PostgreSQL with password authentication (needs DELTA_TEST_POSTGRES, as .ci/run sets it):
  .ci/postgres.sh adds the role `delta_pw` (password below) owning `delta_pw_test`, with a scram-sha-256 line in
  pg_hba.conf; this test derives that role's URL from DELTA_TEST_POSTGRES (same host and port) and creates the role
  through the trust superuser when a server was started otherwise. Every command that takes --storage runs with
  that URL: tuning.search (a tiny run, given through $DELTA_STORAGE; a server that is down; a wrong password; an
  export with no study), studies.compare (its study table, and a missing study), studies.fair (one controller, one
  seed, one trial) and studies.bench --postgres (its workers section, 2 trials a run instead of 400). Searched for
  the password: every stdout and stderr (file descriptors, so the worker processes' and libpq's too), the exported
  YAML files, the attributes of every study and trial in the database, and a pg_dump of it. The ways that need no
  password in the URL, as the README gives them, connect: PGPASSWORD, a password
  file and a service file.
"""

from __future__ import annotations

import glob
import json
import os
import socket
import subprocess
import uuid
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest
import yaml

import tuning.storage as ts
from tuning.cli import run_cli

PG = os.environ.get("DELTA_TEST_POSTGRES")
needs_pg = pytest.mark.skipif(not PG, reason="DELTA_TEST_POSTGRES is not set: no PostgreSQL server to test against")
ROLE, DB, PASSWORD = "delta_pw", "delta_pw_test", "S3cr3t-Delta-Pw"  # as .ci/postgres.sh creates them
ROOT = Path(__file__).resolve().parents[1]
TINY = ["--scenario", "1", "--controller", "pd", "--trials", "2", "--duration", "2", "--no-summary"]


# --- the display helpers ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("url, shown", [
    ("postgresql://tuner:S3cr3t-9@dbhost:5433/delta", "postgresql://tuner:***@dbhost:5433/delta"),
    ("postgresql+psycopg://tuner:pw%40x@[::1]/delta", "postgresql+psycopg://tuner:***@[::1]/delta"),
    ("mysql://tuner:pa/ss@dbhost/delta", "mysql://tuner:***@dbhost/delta"),
    ("postgres://tuner:S3cr3t-9@dbhost/delta", "postgres://tuner:***@dbhost/delta"),  # a scheme Optuna refuses
    ("postgresql://tuner:p@ss@dbhost/delta", "postgresql://tuner:***@dbhost/delta"),  # SQLAlchemy stops at '@'
    ("postgresql://tuner:secret", "postgresql://tuner:***"),  # SQLAlchemy cannot parse it
    ("postgresql://dbhost/delta?password=S3cr3t-9&sslmode=require",
     "postgresql://dbhost/delta?password=***&sslmode=require"),
])
def test_display_url_masks_the_password_and_keeps_the_rest(url, shown):
    assert ts.display_url(url) == shown
    assert ts.has_password(url)
    bare = ts.url_without_password(url)
    assert ":***" not in bare and "S3cr3t" not in bare and "secret" not in bare and "pa/ss" not in bare
    assert "tuner" in bare or "tuner" not in url


@pytest.mark.parametrize("url", ["journal:runs/optuna-journal.log", "runs/x.log", "sqlite:///runs/t.db",
                                 "postgresql://delta@127.0.0.1:54329/delta_test", "postgresql:///?service=delta",
                                 "postgresql://", "postgresql://dbhost:5432/delta"])
def test_urls_without_a_password_are_unchanged(url):
    assert ts.display_url(url) == url and ts.url_without_password(url) == url and not ts.has_password(url)


class _Unprintable:
    def __str__(self):
        raise RuntimeError("no")


@pytest.mark.parametrize("odd", [None, 5, b"postgresql://u:S3cr3t-9@h/d", "", "://", "postgresql://u:@h/d",
                                 "postgresql://:S3cr3t-9@h/d", "postgresql://u:S3cr3t-9@h:notaport/d",
                                 "postgresql://u:S3cr3t-9@@@", "postgresql://u:S3cr3t-9\x00@h/d", "x" * 100_000,
                                 "postgresql://ü:S3cr3t-9@hö/d", _Unprintable()], ids=lambda v: repr(v)[:40])
def test_odd_urls_never_raise_and_never_show_a_password(odd):
    for f in (ts.display_url, ts.url_without_password, ts.has_password):
        assert "S3cr3t" not in str(f(odd))
    if isinstance(odd, str):
        assert "S3cr3t" not in ts.hide_password(f"cannot open {odd!r}: {odd}", odd)


def test_a_drivers_message_is_scrubbed():
    url = "postgresql://tuner:S3cr3t-9@1234@dbhost/delta"  # SQLAlchemy's host: '1234@dbhost'
    msg = ts.hide_password(f"could not parse {url}; failed to resolve host '1234@dbhost'; S3cr3t-9%40", url)
    assert "S3cr3t" not in msg and "1234" not in msg and "postgresql://tuner:***@dbhost/delta" in msg
    with pytest.raises(ts.StorageError) as exc:
        ts.check_storage("postgres://tuner:S3cr3t-9@dbhost/delta")  # unsupported: the message quotes it
    assert "S3cr3t" not in str(exc.value) and "postgres://tuner:***@dbhost/delta" in str(exc.value)


# --- DELTA_STORAGE ----------------------------------------------------------------------------------------------

STORAGE_COMMANDS = {"tuning/job.py": "tuning.search", "studies/compare.py": "studies.compare",
                    "studies/fair.py": "studies.fair"}  # a source that declares --storage -> the command taking it


def test_every_command_taking_storage_says_where_its_default_comes_from(capsys):
    declares = sorted(str(p.relative_to(ROOT)) for d in ("tuning", "studies") for p in (ROOT / d).rglob("*.py")
                      if '"--storage",' in p.read_text())
    assert declares == sorted(STORAGE_COMMANDS), "a new --storage: add its command here, and DELTA_STORAGE to it"
    import importlib

    for module in STORAGE_COMMANDS.values():
        with pytest.raises(SystemExit):
            importlib.import_module(module).main(["--help"])
        out = " ".join(capsys.readouterr().out.split())
        assert "$DELTA_STORAGE if set" in out and "the flag wins over the variable" in out, module


def test_the_flag_wins_over_the_variable_and_the_variable_over_the_default(monkeypatch, tmp_path, capsys):
    from studies import compare, fair
    from tuning import search

    def parsed(env):
        if env is None:
            monkeypatch.delenv(ts.STORAGE_ENV, raising=False)
        else:
            monkeypatch.setenv(ts.STORAGE_ENV, env)
        return (search.build_parser().parse_args(["--scenario", "1"]).storage,
                search.build_parser().parse_args(["--scenario", "1", "--storage", "journal:flag.log"]).storage,
                fair.build_parser().parse_args(["--trials", "1"]).storage)

    assert parsed(None) == (ts.DEFAULT_STORAGE, "journal:flag.log", "journal:runs/fair-journal.log")
    assert parsed("journal:env.log") == ("journal:env.log", "journal:flag.log", "journal:env.log")
    # compare builds its parser in main: its error names the storage it read (a missing journal, nothing created)
    monkeypatch.chdir(tmp_path)
    for argv, used, not_used in (([], "env.log", "flag.log"), (["--storage", "journal:flag.log"], "flag.log",
                                                                 "env.log")):
        assert run_cli(compare.main, argv + ["--studies", "s"]) == 2
        err = capsys.readouterr().err
        assert used in err and not_used not in err, err
    assert list(tmp_path.iterdir()) == []


def test_tune_does_not_read_the_variable(monkeypatch, tmp_path):
    from tuning import Problem, tune

    monkeypatch.setenv(ts.STORAGE_ENV, f"journal:{tmp_path / 'never.log'}")
    res = tune(Problem(controller="pd", scenarios=(1,), duration=2.0), n_trials=1, verdict=False)
    assert res.storage_label == "in memory" and list(tmp_path.iterdir()) == []


# --- a real PostgreSQL with password authentication -------------------------------------------------------------

def _connects(url: str) -> bool:
    import psycopg

    try:
        psycopg.connect(url, connect_timeout=10).close()
        return True
    except psycopg.OperationalError:
        return False


@pytest.fixture(scope="module")
def pg():
    """The password role's URL on DELTA_TEST_POSTGRES's server; the role and its database made if missing (a server
    not started by .ci/postgres.sh, through its trust superuser). scram: a wrong password is refused there."""
    if not PG:
        pytest.skip("DELTA_TEST_POSTGRES is not set")
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(PG)
    host, port = u.host or "127.0.0.1", u.port or 5432
    url = f"postgresql://{ROLE}:{PASSWORD}@{host}:{port}/{DB}"
    if not _connects(url):
        try:
            with psycopg.connect(f"postgresql://postgres@{host}:{port}/postgres", autocommit=True) as c:
                verb = "ALTER" if c.execute("SELECT 1 FROM pg_roles WHERE rolname = %s", (ROLE,)).fetchone() \
                    else "CREATE"
                c.execute(f"{verb} ROLE {ROLE} LOGIN PASSWORD '{PASSWORD}'")
                if not c.execute("SELECT 1 FROM pg_database WHERE datname = %s", (DB,)).fetchone():
                    c.execute(f"CREATE DATABASE {DB} OWNER {ROLE}")
        except psycopg.OperationalError as exc:
            pytest.skip(f"no role {ROLE} on {host}:{port}, and no trust superuser to create it ({exc})")
    assert _connects(url)
    wrong = url.replace(PASSWORD, "Wr0ng-Pw-" + PASSWORD[::-1])
    return SimpleNamespace(url=url, host=host, port=port, wrong=wrong, scram=not _connects(wrong),
                           shown=f"postgresql://{ROLE}:***@{host}:{port}/{DB}",
                           bare=f"postgresql://{ROLE}@{host}:{port}/{DB}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dump(pg) -> str:
    """pg_dump of the database (the role owns it), or every row of its tables without pg_dump."""
    tools = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_dump"), key=lambda p: int(Path(p).parts[-3]))
    env = {**os.environ, "PGPASSWORD": PASSWORD}
    if tools:
        r = subprocess.run([tools[-1], "-h", pg.host, "-p", str(pg.port), "-U", ROLE, DB], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "COPY public.trials" in r.stdout  # the data, not only the schema
        return r.stdout + r.stderr
    import psycopg

    with psycopg.connect(pg.url) as c:
        tables = [r[0] for r in c.execute("SELECT tablename FROM pg_tables WHERE schemaname = 'public'")]
        return "\n".join(str(row) for t in tables for row in c.execute(f'SELECT t::text FROM public."{t}" t'))


def _attributes(storage) -> str:
    """Every study's and trial's user and system attributes, as text."""
    parts = []
    for s in storage.get_all_studies():
        sid = s._study_id
        parts.append(json.dumps([s.study_name, storage.get_study_user_attrs(sid),
                                 storage.get_study_system_attrs(sid)], default=str))
        parts += [json.dumps([t.user_attrs, t.system_attrs], default=str)
                  for t in storage.get_all_trials(sid, deepcopy=False)]
    return "\n".join(parts)


@needs_pg
def test_no_command_shows_the_password(pg, monkeypatch, tmp_path, capfd):
    """Every command that takes --storage, with the password role's URL; the password appears in no output."""
    import studies.bench as bench
    from studies import compare, fair
    from tuning import search

    monkeypatch.chdir(tmp_path)
    tag = uuid.uuid4().hex[:8]
    study, seen = f"secrets-{tag}", {}  # what each command showed: name -> text

    def run(name, main, argv, rc=None):
        code = run_cli(main, argv)
        out, err = capfd.readouterr()
        seen[name] = out + err
        assert "Traceback" not in err and (rc is None or code == rc), (name, code, out, err)
        return out, err

    storage = ts.open_storage(pg.url)
    before = set(ts.study_names(storage))
    try:
        # tuning.search through $DELTA_STORAGE (what keeps it out of the shell's history)
        monkeypatch.setenv(ts.STORAGE_ENV, pg.url)
        out, err = run("tuning.search", search.main, TINY + ["--study", study, "--export", "g.yaml"], rc=0)
        assert f"study {study!r} in {pg.shown}:" in out + err
        assert f"optuna-dashboard {pg.bare};" in out and f"--storage {pg.bare} --study-name {study}" in out
        assert ts.PASSWORD_HINT in out
        assert yaml.safe_load(Path("g.yaml").read_text())["tuned"]["storage"] == pg.shown
        # the flag wins over the variable: a server that is down
        down = pg.url.replace(f":{pg.port}/", f":{_free_port()}/")
        _, err = run("tuning.search, server down", search.main, TINY + ["--storage", down, "--study", study], rc=1)
        assert f"--storage: cannot open {ts.display_url(down)!r}" in err
        monkeypatch.delenv(ts.STORAGE_ENV)
        if pg.scram:  # the server checks the password: a wrong one is refused, and not shown either
            _, err = run("tuning.search, wrong password", search.main, TINY + ["--storage", pg.wrong], rc=1)
            assert "password authentication failed" in err and "Wr0ng" not in err
        _, err = run("tuning.search, export only", search.main,
                     ["--scenario", "1", "--controller", "pd", "--trials", "0", "--storage", pg.url,
                      "--study", f"none-{tag}"], rc=2)
        assert f"in {pg.shown} to export from" in err
        # studies.compare: its study table, and a study it lacks
        out, _ = run("studies.compare", compare.main,
                     ["--storage", pg.url, "--studies", study, "--controllers", "pd", "--scenarios", "1",
                      "--duration", "2", "--out", "cmp"], rc=0)
        assert study in out
        _, err = run("studies.compare, no such study", compare.main,
                     ["--storage", pg.url, "--studies", f"none-{tag}", "--out", "cmp"], rc=2)
        assert f"in {pg.shown} (it holds:" in err
        # studies.fair: one controller, one seed, one trial
        run("studies.fair", fair.main, ["--storage", pg.url, "--trials", "1", "--controllers", "pd", "--seed", "1",
                                        "--scenarios", "1", "--duration", "2", "--max-torque", "1e6",
                                        "--out", "fair"])
        # studies.bench --postgres: the workers section's study is 400 trials a run (100 with --quick, which
        # drops --postgres): here 2, on the journal and on PostgreSQL, with 1 and 2 workers
        real = bench.bench_workers
        monkeypatch.setattr(bench, "bench_workers", lambda n, url, problem: real(2, url, problem))
        out, _ = run("studies.bench --postgres", bench.main,
                     ["--sections", "workers", "--postgres", pg.url, "--controller", "pd", "--scenario", "1",
                      "--duration", "2"], rc=0)
        assert "postgresql" in out and "FAILED" not in out
        seen["exported YAML"] = "\n".join(p.read_text() for p in tmp_path.rglob("*.yaml"))
        seen["study and trial attributes"] = _attributes(storage)
        seen["pg_dump"] = _dump(pg)
    finally:
        for name in set(ts.study_names(storage)) - before:  # keep the database small between local runs
            optuna.delete_study(study_name=name, storage=storage)
    assert len(seen) >= 9 and all(seen.values())
    leaked = [name for name, text in seen.items() if PASSWORD in text]
    assert not leaked, f"the password appears in: {leaked}"


@needs_pg
def test_the_readme_ways_without_a_password_in_the_url(pg, monkeypatch, tmp_path):
    """PGPASSWORD, a password file and a service file reach the server; the URL then holds no password."""
    if not pg.scram:
        pytest.skip("the server does not check this role's password (no scram-sha-256 line: not .ci/postgres.sh)")
    from sqlalchemy import create_engine, text

    def user(url):
        with create_engine(url).connect() as c:
            return c.execute(text("SELECT current_user")).scalar()

    monkeypatch.setenv("PGPASSWORD", PASSWORD)
    assert user(pg.bare) == ROLE
    monkeypatch.delenv("PGPASSWORD")
    (tmp_path / "pgpass").write_text(f"{pg.host}:{pg.port}:{DB}:{ROLE}:{PASSWORD}\n")
    (tmp_path / "pgpass").chmod(0o600)
    monkeypatch.setenv("PGPASSFILE", str(tmp_path / "pgpass"))
    assert user(pg.bare) == ROLE
    monkeypatch.delenv("PGPASSFILE")
    (tmp_path / "services.conf").write_text(
        f"[delta]\nhost={pg.host}\nport={pg.port}\ndbname={DB}\nuser={ROLE}\npassword={PASSWORD}\n")
    monkeypatch.setenv("PGSERVICEFILE", str(tmp_path / "services.conf"))
    assert user("postgresql:///?service=delta") == ROLE
    monkeypatch.setenv("PGSERVICE", "delta")
    assert user("postgresql://") == ROLE
