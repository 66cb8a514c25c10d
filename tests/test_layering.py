"""Imports point one way, model <- controllers <- tuning <- studies, and no package's modules import each other in a
cycle: import-linter's contracts in pyproject.toml (a layers contract does not see a cycle inside one package, so an
acyclic-siblings contract covers that)."""

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lint_imports(cwd: Path, env: dict) -> subprocess.CompletedProcess:
    """import-linter's own command (the `test` extra installs it beside this Python)."""
    beside = Path(sys.executable).with_name("lint-imports")
    exe = str(beside) if beside.exists() else shutil.which("lint-imports")
    assert exe, "lint-imports not found: pip install -e '.[test]'"
    return subprocess.run([exe, "--no-cache", "pyproject.toml"], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=120)


def test_the_project_keeps_its_layers_and_has_no_import_cycle(cli_env):
    r = lint_imports(ROOT, cli_env)
    assert r.returncode == 0, r.stdout + r.stderr
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    assert {c["type"] for c in contracts} == {"layers", "acyclic_siblings"}
    assert not any(c.get("ignore_imports") for c in contracts), "no exception is recorded"
    assert r.stdout.count(" KEPT") == len(contracts), r.stdout


def test_the_contracts_catch_a_wrong_way_import_and_a_cycle(tmp_path, cli_env):
    """The same contracts on a copy of the layout with one import the wrong way (model -> tuning) and one cycle
    inside a package (controllers.a <-> controllers.b): both are reported."""
    for pkg in ("model", "controllers", "tuning", "studies"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "model" / "m.py").write_text("import tuning\n")
    (tmp_path / "controllers" / "a.py").write_text("from . import b\n")
    (tmp_path / "controllers" / "b.py").write_text("def f():\n    from . import a  # a lazy import is an import\n")
    config = (ROOT / "pyproject.toml").read_text()
    (tmp_path / "pyproject.toml").write_text(config[config.index("[tool.importlinter]"):])
    r = lint_imports(tmp_path, {**cli_env, "PYTHONPATH": str(tmp_path)})
    assert r.returncode != 0
    assert "model.m -> tuning" in r.stdout, r.stdout
    assert "No cycles are allowed in controllers" in r.stdout, r.stdout
