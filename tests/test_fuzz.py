"""Fuzzed inputs (Hypothesis): the gains YAML loader, the `--require` parser and the requirements YAML,
DeltaParams.from_yaml and the storage URL check. Whatever they are given, they return a valid object or raise an
InputError whose message is one line, never another exception.

The documents are YAML dumped from generated trees (dicts, lists and scalars, with the loaders' own keys mixed in),
YAML-ish text glued from tokens PyYAML's constructors trip on, any text and raw bytes; the paths include a NUL
byte, a lone surrogate and names that do not exist. The file names hold no line break: such a name is legal, and
the messages print the path as it is (left alone, known). The settings come from the conftest profile (dev; ci
derandomised); `pytest --hypothesis-show-statistics` prints the examples run."""

import contextlib
import os
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from controllers import CONTROLLERS, get_controller
from model import DeltaParams
from model.errors import InputError
from tuning.gains_io import GainsFile, load_gains
from tuning.requirements import METRICS, Requirement, load_requirements, parse_requirement
from tuning.storage import check_storage

# bounded so that the file runs in a few seconds on a loaded machine; the ci profile replays the same examples
FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

PARAM_NAMES = ["g", "m1", "m2", "mp", "R", "r", "L1", "L2", "I_ly", "m_load"]
GAIN_NAMES = sorted({f for c in CONTROLLERS.values() for f in (*c.gains_cls.diagonal, *c.gains_cls.scalars)})

# -- values and documents -----------------------------------------------------------------------------------------
numbers = st.one_of(
    st.floats(), st.integers(), st.booleans(),
    st.integers(min_value=10**308, max_value=10**400),  # ints beyond a float
    st.floats(min_value=1e-9, max_value=10.0),  # plausible values, so that validation goes deeper
)
scalars = st.one_of(st.none(), numbers, st.text(max_size=12), st.sampled_from(PARAM_NAMES + GAIN_NAMES))
keys = st.one_of(st.sampled_from(PARAM_NAMES + GAIN_NAMES + ["controller", "gains", "tuned", "model", "require"]),
                 st.text(max_size=8), st.integers(), st.booleans(), st.none())
trees = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=4),
                     max_leaves=12)
triples = st.lists(numbers, min_size=0, max_size=4)  # a diagonal gain: 3 numbers, or not
plausible = st.floats(min_value=0.05, max_value=5.0)  # a value most fields take
params_maps = st.dictionaries(st.sampled_from(PARAM_NAMES) | keys, numbers | trees, max_size=5)
gains_maps = st.dictionaries(st.sampled_from(GAIN_NAMES) | keys, triples | numbers | trees, max_size=6)


@st.composite
def near_valid(draw, doc: dict, changes: int = 2) -> dict:
    """`doc` (a valid document) with up to `changes` entries, at any depth of its mappings, set to fuzzed values."""
    doc = yaml.safe_load(yaml.safe_dump(doc))  # a deep copy
    for _ in range(draw(st.integers(0, changes))):
        target = doc
        while True:
            inner = [k for k, v in target.items() if isinstance(v, dict)]
            if not inner or draw(st.booleans()):
                break
            target = target[draw(st.sampled_from(inner))]
        key = draw((st.sampled_from(sorted(target, key=str)) | keys) if target else keys)
        target[key] = draw(st.one_of(plausible, st.lists(plausible, min_size=3, max_size=3), numbers, triples, trees))
    return doc


def valid_gains_doc(name: str) -> dict:
    return {"controller": name, "gains": get_controller(name).gains_cls().to_dict(),
            "tuned": {"scenarios": [1], "trial": 3}, "model": DeltaParams().to_dict()}


near_valid_gains = st.sampled_from(sorted(CONTROLLERS)).flatmap(lambda name: near_valid(valid_gains_doc(name)))
near_valid_params = near_valid(DeltaParams().to_dict())
gains_docs = st.fixed_dictionaries({}, optional={
    "controller": st.sampled_from(sorted(CONTROLLERS)) | trees,
    "gains": gains_maps | trees,
    "tuned": trees,
    "model": params_maps | trees,
    "extra": trees,
})

# YAML-ish text glued from tokens: tags whose constructors raise plain errors, anchors, flow and block syntax
TOKENS = ["a", "g", "mu", "require", ":", ": ", " ", "\n", "- ", "[", "]", "{", "}", ",", "?", "'", '"', "#", "&x ",
          "*x", "!!int ", "!!float ", "!!bool ", "!!timestamp ", "!!binary ", "!!str ", "!!map ", "!!seq ", "!!set ",
          "!!omap ", "!!python/name:os.system ", "<<: ", "''", "0x", "0b", "0o", "1e400", "1.0e+400", ".nan", "-.inf",
          "2001-13-01", "2001-02-29", "12:30:99", "1_0", "9" * 400, "~", "yes", "\t", "\ufeff", "%YAML 1.1\n---\n",
          "controller: pd\n", "gains: ", "rms<=0.2mrad", "conv<=1e999999999"]
yamlish = st.lists(st.sampled_from(TOKENS), max_size=24).map("".join)


def dumped(doc) -> str:
    return yaml.safe_dump(doc, allow_unicode=True)


contents = st.one_of(
    gains_docs.map(dumped), trees.map(dumped), params_maps.map(dumped), yamlish,
    st.text(max_size=200), st.binary(max_size=200),
)

# -- paths -----------------------------------------------------------------------------------------------------------
name_chars = st.characters(exclude_categories=(), exclude_characters="/")  # lone surrogates and line breaks included
names = st.text(name_chars, min_size=1, max_size=16)
odd_names = st.one_of(
    st.builds(lambda a, b: a + "\0" + b, st.text(name_chars, max_size=6), st.text(name_chars, max_size=6)),
    st.builds(lambda a: a + "\ud800", st.text(name_chars, max_size=6)),  # not encodable as a file name
    names, st.just("."), st.just(".."), st.just("x" * 300),  # a name too long
)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    """A folder of the module's own (Hypothesis runs many examples per test: not one tmp_path each)."""
    d = tmp_path_factory.mktemp("fuzz")
    (d / "sub").mkdir()
    return d


def valid_or_one_line(call, *args, valid: type | tuple[type, ...] = object):
    """call(*args) returns a `valid` object or raises an InputError of one line; any other exception fails."""
    try:
        out = call(*args)
    except InputError as exc:
        msg = str(exc)
        assert msg and len(msg.splitlines()) == 1, f"not one line: {msg!r}"
        event("refused")  # counted in --hypothesis-show-statistics
        return exc
    assert isinstance(out, valid), f"{call.__name__} returned {out!r}"
    event("accepted")
    return out


def write(folder: Path, content: str | bytes) -> Path:
    path = folder / "doc.yaml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_bytes(content.encode("utf-8", "surrogatepass"))
    return path


# -- the gains YAML ---------------------------------------------------------------------------------------------------
@FUZZ
@given(content=st.one_of(near_valid_gains.map(dumped), contents),
       expect=st.none() | st.sampled_from(sorted(CONTROLLERS)))
@example(content="controller: pd\ngains: {kp: [1, 1, " + "9" * 400 + "]}\n", expect=None)  # an int beyond a float
@example(content="controller: [1]\n", expect=None)  # an unhashable name
@example(content="a: 2001-13-01\n", expect=None)  # PyYAML's timestamp raises ValueError
@example(content="!!int ''\n", expect=None)  # ... its int IndexError
@example(content=b"\xff\xfe\x00garbage", expect=None)  # not UTF-8
def test_the_gains_loader_returns_gains_or_one_line(folder, content, expect):
    out = valid_or_one_line(load_gains, write(folder, content), expect, valid=GainsFile)
    if isinstance(out, GainsFile):
        assert out.controller in CONTROLLERS and (expect is None or out.controller == expect)


@FEW
@given(name=odd_names)
def test_the_gains_loader_names_any_path_in_one_line(folder, name):
    valid_or_one_line(load_gains, folder / name, valid=GainsFile)
    valid_or_one_line(load_gains, folder / "sub" / name / "g.yaml", valid=GainsFile)


# -- requirements -----------------------------------------------------------------------------------------------------
digit_runs = st.builds(lambda d, n: d * n, st.sampled_from("0123456789"), st.integers(1, 5000))  # up to 5,000 digits
values = st.one_of(
    st.from_regex(r"[-+0-9.eE]{1,12}", fullmatch=True), st.floats().map(repr), st.decimals().map(str),
    st.builds(lambda m, e: f"{m}e{e}", st.integers(1, 9), st.integers(-10**12, 10**12)),  # huge exponents
    digit_runs, st.just("inf"),
)
units = st.sampled_from(["", "s", "ms", "rad", "mrad", "urad", "nm", "Nm", "nm/s", "N m/s", "kg", "m rad"])
requirement_texts = st.one_of(
    st.builds(lambda s, m, j, op: f"{s}{m}{j}{op}",
              st.just("") | digit_runs.map(lambda d: f"s{d}:") | st.integers(0, 9).map(lambda n: f"s{n}:"),
              st.sampled_from(sorted(METRICS)) | st.from_regex(r"[a-z]{1,8}", fullmatch=True),
              st.just("") | st.integers(0, 9).map(lambda n: f"_{n}") | digit_runs.map(lambda d: f"_{d}"),
              st.just("=off") | st.builds(lambda ws, v, u: f"<={ws}{v}{ws}{u}", st.sampled_from(["", " "]),
                                          values, units)),
    st.text(max_size=40),
)


@FUZZ
@given(text=requirement_texts)
@example(text="rms<=1e999999999")  # decimal.Overflow from scaleb
@example(text="conv_" + "1" * 5000 + "<=1")  # int() of more than 4,300 digits
@example(text="s" + "1" * 5000 + ":conv<=1")
def test_the_require_parser_returns_a_requirement_or_one_line(text):
    out = valid_or_one_line(parse_requirement, text, "--require", valid=Requirement)
    if isinstance(out, Requirement):
        assert parse_requirement(str(out)) == out  # what it prints reads back exactly
        assert out.bound is None or out.bound > 0
        assert out.joint in (None, 1, 2, 3)
    else:
        assert str(out).startswith("--require: ")


GOOD = ["rms<=0.2mrad", "conv<=0.3", "s2:conv_1<=0.15s", "peak<=30", "chatter<=500", "rms=off"]
requirement_docs = st.one_of(
    st.fixed_dictionaries({"require": st.lists(st.sampled_from(GOOD) | requirement_texts | trees, max_size=4)})
    .map(dumped),
    trees.map(dumped), yamlish, st.text(max_size=100), st.binary(max_size=100),
)


@FUZZ
@given(content=requirement_docs)
@example(content="require: [rms<=1e999999999]\n")
@example(content="require:\n- conv<=1\n- !!timestamp x\n")  # PyYAML's timestamp raises AttributeError
def test_the_requirements_yaml_returns_requirements_or_one_line(folder, content):
    out = valid_or_one_line(load_requirements, write(folder, content), "--requirements", valid=list)
    if isinstance(out, list):
        assert all(isinstance(r, Requirement) for r in out)


@FEW
@given(name=odd_names)
def test_the_requirements_yaml_names_any_path_in_one_line(folder, name):
    valid_or_one_line(load_requirements, folder / name, valid=list)


# -- DeltaParams.from_yaml --------------------------------------------------------------------------------------------
@FUZZ
@given(content=st.one_of(near_valid_params.map(dumped), params_maps.map(dumped), contents))
@example(content="g: " + "9" * 400 + "\n")  # math.isfinite of an int beyond a float
@example(content="[" * 500)  # PyYAML recurses (RecursionError)
def test_params_from_yaml_returns_params_or_one_line(folder, content):
    out = valid_or_one_line(DeltaParams.from_yaml, write(folder, content), valid=DeltaParams)
    if isinstance(out, DeltaParams):
        assert out.L2 > out.R - out.r > 0


@FEW
@given(name=odd_names)
def test_params_from_yaml_names_any_path_in_one_line(folder, name):
    valid_or_one_line(DeltaParams.from_yaml, folder / name, valid=DeltaParams)
    valid_or_one_line(DeltaParams.from_yaml, str(folder / name), valid=DeltaParams)


# -- the storage URL check -------------------------------------------------------------------------------------------
prefixes = st.sampled_from(["", "journal:", "sqlite:///", "postgresql://", "mysql://", "sqlite://", "journal",
                            "redis:"])
tails = st.sampled_from(["", ".log", "/j.log", ".db", "/"])


@FUZZ
@given(prefix=prefixes, name=odd_names | st.text(max_size=20),
       tail=tails, create=st.booleans())
@example(prefix="journal:", name="a\0b", tail=".log", create=True)  # a NUL byte passed the probe of "."
@example(prefix="", name="\ud800", tail=".log", create=True)  # ... and a lone surrogate
def test_the_storage_check_accepts_or_refuses_in_one_line(folder, prefix, name, tail, create):
    """Relative paths resolve in the module's folder (the check creates nothing, but probes where it would)."""
    url = prefix + name + tail
    if ".." in url or url.removeprefix("journal:").removeprefix("sqlite:///").startswith("/"):
        url = prefix + "x" + tail  # stays inside the folder
    with contextlib.chdir(folder):
        before = sorted(os.listdir("."))
        valid_or_one_line(check_storage, url, create, valid=type(None))
        assert sorted(os.listdir(".")) == before  # nothing created, no probe left behind



@example(name="no\nsuch.yaml")
@example(name="a\u2028b.yaml")
@FEW
@given(name=st.text(max_size=20))
def test_a_path_with_a_line_break_still_gives_one_line(folder, name):
    """A file name may hold a line break; the error that quotes it is still one line."""
    with contextlib.chdir(folder):
        valid_or_one_line(load_gains, name, valid=GainsFile)
