"""The gains YAML's `tuned` section is strict (tuning/tuned.py) and a replay follows what it records: a misspelt key
exits 2 with one line naming it, its section and the nearest valid key, from the commands and as GainsFileError from
the library; every key the export writes, a subclass's fields and a YAML exported by the code before this schema
load; a YAML tuned on the circle replays on the circle with no flag given."""

import dataclasses
import shutil
from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from studies import codegen
from studies import simulate as simulate_cmd
from tuning import Problem, tune
from tuning.cli import run_cli
from tuning.gains_io import GainsFileError, load_gains
from tuning.tuned import tuned_schema

DATA = Path(__file__).resolve().parent / "data"
MAIN_YAML = DATA / "main-6a62044-pd-circle.yaml"  # exported by main at 6a62044, before this schema: tuned on the circle


def with_tuned(tmp_path: Path, **changes) -> Path:
    """The committed YAML with `tuned` keys renamed or replaced: {old: (new_key, value)}."""
    doc = yaml.safe_load(MAIN_YAML.read_text())
    for old, (new, value) in changes.items():
        tuned = doc["tuned"]
        v = tuned.pop(old) if old in tuned else None
        tuned[new] = v if value is None else value
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.mark.parametrize("wrong,right", [("trajectroy", "trajectory"), ("scenaros", "scenarios")])
def test_a_misspelt_tuned_key_exits_2_naming_it_and_the_nearest_key(tmp_path, capsys, wrong, right):
    path = with_tuned(tmp_path, **{right: (wrong, None)})
    line = f"tuned: unknown key {wrong!r} (did you mean {right!r}?)"
    for main, extra in ((simulate_cmd.main, ["--duration", "2"]), (codegen.main, ["--out", str(tmp_path / "c")])):
        assert run_cli(main, ["--gains", str(path), *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and line in err, err
    assert not (tmp_path / "c").exists()  # nothing created
    with pytest.raises(GainsFileError, match=line.replace("(", r"\(").replace(")", r"\)").replace("?", r"\?")):
        load_gains(path)


@pytest.mark.parametrize("key,value,says", [
    ("duration", "10", "tuned.duration: expected a positive number, got '10'"),
    ("scenarios", 2, "tuned.scenarios: expected a non-empty list of scenario numbers"),
    ("start", "homee", "tuned.start: expected one of home, reference"),
    ("drive", {2: {"tau_maxx": 5.0}}, "tuned.drive.2.tau_maxx: unknown key (did you mean 'tau_max'?)"),
    ("meets_requirements", "yes", "tuned.meets_requirements: expected true or false"),
])
def test_a_value_of_the_wrong_type_is_refused_naming_the_key(tmp_path, key, value, says):
    with pytest.raises(GainsFileError) as err:
        load_gains(with_tuned(tmp_path, **{key: (key, value)}))
    assert says in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_the_strict_sections_suggest_the_nearest_key_too(tmp_path):
    doc = yaml.safe_load(MAIN_YAML.read_text())
    cases = {"top": ("tunned", "tuned"), "gains": ("kpp", "kp"), "model": ("m_lod", "m_load")}
    for section, (wrong, right) in cases.items():
        d = yaml.safe_load(yaml.safe_dump(doc))
        where = d if section == "top" else d[section]
        where[wrong] = where.pop(right) if right in where else 0.0
        path = tmp_path / f"{section}.yaml"
        path.write_text(yaml.safe_dump(d))
        with pytest.raises(GainsFileError, match=rf"did you mean '{right}'\?"):
            load_gains(path)


def test_every_key_the_export_writes_loads_back(tmp_path):
    """Exports of problems that write the optional keys (robust draws, a random disturbance, a requirement, two
    scenarios) load under the strict schema, and every key they hold is in it."""
    problems = [Problem(controller="pd", scenarios=(1,), duration=2.0),
                Problem(controller="pd", scenarios=(1, 2), duration=2.0, robust=2, disturbance="random",
                        requirements="peak<=500")]
    for i, p in enumerate(problems):
        res = tune(p, n_trials=2, seed=0, verdict=False)
        path = res.save(tmp_path / f"{i}.yaml")
        tuned = yaml.safe_load(path.read_text())["tuned"]
        assert set(tuned) <= set(tuned_schema()), set(tuned) - set(tuned_schema())
        assert load_gains(path).tuned == tuned


@dataclasses.dataclass(frozen=True)
class PayloadProblem(Problem):
    payload_guess: float = 0.25  # kg


def test_a_subclass_field_loads_anywhere_once_its_export_lists_it(tmp_path):
    res = tune(PayloadProblem(controller="pd", scenarios=(1,), duration=2.0), n_trials=2, seed=0, verdict=False)
    path = res.save(tmp_path / "s.yaml")
    doc = yaml.safe_load(path.read_text())
    assert doc["tuned"]["payload_guess"] == 0.25 and doc["tuned"]["added_fields"] == ["payload_guess"]
    assert load_gains(path).tuned["payload_guess"] == 0.25  # with the base Problem: the file says what it adds
    del doc["tuned"]["added_fields"]  # a file that does not say: only the subclass knows the field
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(GainsFileError, match="unknown key 'payload_guess'"):
        load_gains(path)
    assert load_gains(path, problem_cls=PayloadProblem).tuned["payload_guess"] == 0.25


def test_a_yaml_of_the_code_before_replays_on_its_circle_with_no_flag(tmp_path, capsys):
    """Exported by main at 6a62044 (tuned on the circle, scenario 2): it loads under the strict schema, and
    studies.simulate replays it on the circle and scenario 2 without a flag and without a note."""
    path = tmp_path / "old.yaml"
    shutil.copy(MAIN_YAML, path)
    assert run_cli(simulate_cmd.main, ["--gains", str(path)]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == "pd, scenario 2, start home, circle, 10 s", out
    assert "note:" not in err, err
    assert run_cli(simulate_cmd.main, ["--gains", str(path), "--trajectory", "figure8"]) == 0
    assert "trajectory figure8 (tuned: circle)" in capsys.readouterr().err  # a flag wins, with one note


KEYS = sorted(tuned_schema())


@st.composite
def typos(draw):
    """A valid key with one letter dropped, doubled, swapped or replaced, that is no valid key."""
    key = draw(st.sampled_from(KEYS))
    i = draw(st.integers(0, len(key) - 1))
    how = draw(st.sampled_from(("drop", "double", "swap", "replace")))
    letter = draw(st.sampled_from("abcdefghijklmnopqrstuvwxyz_"))
    wrong = {"drop": key[:i] + key[i + 1:], "double": key[:i] + key[i] + key[i:],
             "swap": key[:i] + key[i + 1:i + 2] + key[i:i + 1] + key[i + 2:],
             "replace": key[:i] + letter + key[i + 1:]}[how]
    return key, wrong


@given(typos())
def test_fuzz_a_typo_of_any_tuned_key_is_refused_with_one_line(tmp_path_factory, case):
    key, wrong = case
    if wrong in KEYS or not wrong:
        return  # a typo that is another valid key (or nothing) is not a typo
    doc = yaml.safe_load(MAIN_YAML.read_text())
    doc["tuned"][wrong] = doc["tuned"].pop(key, 1.0)
    path = tmp_path_factory.mktemp("typo") / "g.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(GainsFileError) as err:
        load_gains(path)
    text = str(err.value)
    assert f"tuned: unknown key {wrong!r}" in text and "\n" not in text, text
    if len(key) >= 6:  # one edit of a longer key: the key itself is among the nearest
        assert "(did you mean '" in text, text
