import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quick_start_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    cmds = re.findall(r"```bash\n(.+?)\n```", quick, flags=re.S)
    assert len(cmds) == 2
    assert cmds[0].startswith("pip install") and "python -m tuning.search --scenario 2" in cmds[0]
    assert cmds[1].startswith("pip install") and "pytest" in cmds[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert cmds[1] in ci.splitlines()
