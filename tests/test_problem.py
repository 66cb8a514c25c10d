"""tuning.Problem, the one place that declares what a trial scores: it validates itself (errors name the field), and
the command line, the stored config, the study name and the YAML's tuned section all derive from its fields."""

import dataclasses
from dataclasses import dataclass, field

import pytest
import yaml

from tuning.problem import COMMANDS, Problem, ProblemError, option, problem_flags
from tuning.search import build_parser, config_from_args, main
from tuning.storage import open_storage


def option_strings(ap) -> set[str]:
    return {s for a in ap._actions for s in a.option_strings}


def parsers(cls: type[Problem] = Problem) -> dict:
    """The parser of each command that tunes, for Problem class `cls`."""
    import studies.bench
    import studies.fair
    import studies.seeds
    import tuning.search

    return {"tuning.search": tuning.search.build_parser(cls), "studies.fair": studies.fair.build_parser(cls),
            "studies.seeds": studies.seeds.build_parser(cls), "studies.bench": studies.bench.build_parser(cls)}


def test_every_command_that_tunes_declares_what_it_sets_itself():
    assert set(COMMANDS) == {"tuning.search", "studies.fair", "studies.seeds", "studies.bench"}
    names = {f.name for f in dataclasses.fields(Problem)}
    for command, takes in COMMANDS.items():
        assert set(takes.fixed) <= names and set(takes.defaults) <= names, command
        assert all(why.strip() for why in takes.fixed.values()), command  # each exception says why
    assert "controller" in COMMANDS["studies.fair"].fixed  # the issue's own example


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(Problem)])
def test_every_field_is_a_flag_of_the_search_and_reaches_the_config_and_the_yaml(name, tmp_path, capsys):
    flags = problem_flags()[name]
    for command, ap in parsers().items():
        fixed = name in COMMANDS[command].fixed
        present = set(flags) & option_strings(ap)
        if fixed:  # the command sets it itself: no flag of the field's own (fair's --max-torque is its own)
            assert not present or command == "studies.fair", (command, name)
        else:
            assert set(flags) <= present, (command, name, flags)
    p = Problem(controller="pd", scenarios=(1,))
    stored = {"disturbance_seed": "seed_disturbance"}.get(name, name)
    assert stored in p.config()
    in_yaml = {"requirements": "requirements_stated", "robust_cvar": "robust", "robust_seed": "robust",
               "disturbance_seed": None,  # the seed is recorded where it is used (random)
               "params": None}.get(name, name)  # the plant: the YAML's model section (tests/test_robot.py)
    if in_yaml is not None:
        assert in_yaml in p.tuned()


@pytest.mark.parametrize("kw, field_name", [
    ({"controller": "lqr"}, "controller"), ({"scenarios": ()}, "scenarios"), ({"scenarios": (9,)}, "scenarios"),
    ({"cost": "mse"}, "cost"), ({"effort_weight": -1.0}, "effort_weight"), ({"duration": 0.5}, "duration"),
    ({"max_torque": 0.0}, "max_torque"), ({"trajectory": "square"}, "trajectory"), ({"start": "moon"}, "start"),
    ({"disturbance": "wind"}, "disturbance"), ({"disturbance_scale": float("nan")}, "disturbance_scale"),
    ({"formulation": "euler"}, "formulation"), ({"robust": -2}, "robust"), ({"robust_cvar": 0.5}, "robust_cvar"),
    ({"multi_objective": True}, "multi_objective"), ({"requirements": ("s3:rms<=1e-4",)}, "requirements"),
    ({"drive": {"tau_max": -1.0}}, "drive"), ({"disturbance_seed": -1}, "disturbance_seed"),
])
def test_a_bad_field_is_refused_naming_it(kw, field_name):
    with pytest.raises(ProblemError) as exc:
        Problem(**kw)
    assert exc.value.field == field_name and str(exc.value).startswith(f"{field_name}: ")


def test_the_command_line_maps_a_field_error_to_its_flag(capsys):
    assert_exits_2 = pytest.raises(ValueError, match=r"^--duration: expected more than 1 s")
    with assert_exits_2:
        config_from_args(build_parser().parse_args(["--scenario", "1", "--duration", "0.5"]))


def test_a_problem_is_frozen_and_hashable():
    p = Problem(scenarios=(2, 2, 1), drive={"tau_max": 30.0})
    assert p.scenarios == (2, 1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.cost = "iae"
    with pytest.raises(TypeError):
        p.drive["tau_max"] = 10.0
    assert hash(p) == hash(Problem(scenarios=(2, 1), drive={"tau_max": 30.0}))


def test_seed_maps_onto_the_problems_two_seeds_unless_they_are_given():
    parse = lambda *a: config_from_args(build_parser().parse_args(["--scenario", "2", *a]))  # noqa: E731
    cfg = parse("--seed", "7")
    assert (cfg.seed, cfg.problem.disturbance_seed, cfg.problem.robust_seed) == (7, 7, 7)
    cfg = parse("--seed", "7", "--robust-seed", "3")
    assert (cfg.seed, cfg.problem.disturbance_seed, cfg.problem.robust_seed) == (7, 7, 3)
    cfg = parse()
    assert (cfg.seed, cfg.problem.disturbance_seed, cfg.problem.robust_seed) == (None, 0, 0)


@dataclass(frozen=True)
class WithPayloadGuess(Problem):
    """A field a user adds: it must reach the flags, the stored config, the name and the YAML with no other edit."""

    payload_guess: float = field(default=0.0, metadata=option(
        "--payload-guess", type=float, metavar="KG", help="what the user believes the payload is"))


def test_a_field_added_by_a_subclass_reaches_every_place(tmp_path, capsys):
    for command, parser in parsers(WithPayloadGuess).items():
        assert "--payload-guess" in option_strings(parser), command
        a = parser.parse_args(["--scenario" if command != "studies.fair" else "--scenarios", "1",
                               "--payload-guess", "0.25"] + (["--trials", "1"] if command == "studies.fair" else []))
        from tuning.problem import problem_from_args

        fixed = {k: getattr(Problem(scenarios=(1,)), k) for k in COMMANDS[command].fixed}  # what it sets itself
        p = problem_from_args(a, WithPayloadGuess, fixed=fixed)
        assert isinstance(p, WithPayloadGuess) and p.payload_guess == 0.25, command
    ap = build_parser(WithPayloadGuess)
    url = f"journal:{tmp_path / 'j.log'}"
    a = ap.parse_args(["--scenario", "1", "--controller", "pd", "--payload-guess", "0.25", "--trials", "1",
                       "--storage", url, "--export", str(tmp_path / "g.yaml"), "--no-summary"])
    cfg = config_from_args(a, WithPayloadGuess)
    p = cfg.problem
    assert isinstance(p, WithPayloadGuess) and p.payload_guess == 0.25
    assert p.config()["payload_guess"] == 0.25 and p.tuned()["payload_guess"] == 0.25
    assert p.study_name() == "pd-s1-ise-payload_guess0.25"
    from tuning.search import report, run_search

    res = run_search(cfg, log=lambda _: None)
    report(res)
    import optuna

    study = optuna.load_study(study_name=p.study_name(), storage=open_storage(url))
    assert study.user_attrs["config"]["payload_guess"] == 0.25
    assert yaml.safe_load((tmp_path / "g.yaml").read_text())["tuned"]["payload_guess"] == 0.25


def test_the_search_derives_name_config_and_export_from_the_problem(tmp_path, capsys):
    url = f"journal:{tmp_path / 'j.log'}"
    out = tmp_path / "g.yaml"
    assert main(["--scenario", "1", "--controller", "pd", "--trials", "2", "--duration", "3", "--seed", "1",
                 "--storage", url, "--export", str(out), "--no-summary"]) == 0
    p = Problem(controller="pd", scenarios=(1,), duration=3.0, disturbance_seed=1, robust_seed=1)
    import optuna

    study = optuna.load_study(study_name=p.study_name(), storage=open_storage(url))
    assert study.study_name == "pd-s1-ise-T3" and study.user_attrs["config"] == p.config()
    tuned = yaml.safe_load(out.read_text())["tuned"]
    assert {k: tuned[k] for k in p.tuned()} == yaml.safe_load(yaml.safe_dump(p.tuned()))


def test_problem_takes_one_requirement_or_scenario_as_typed_and_refuses_other_types():
    """A single requirement text or Requirement, and a single scenario number, are what a user types; anything
    else is refused naming the field and the type expected (a string was read letter by letter before)."""
    from tuning.requirements import parse_requirement

    assert Problem(requirements="peak<=500").requirements == (parse_requirement("peak<=500"),)
    assert Problem(requirements=parse_requirement("rms<=1mrad")).requirements == (parse_requirement("rms<=1mrad"),)
    assert Problem(scenarios=3).scenarios == (3,) and Problem(scenarios=[2, 3]).scenarios == (2, 3)
    for field_name, value, says in (
            ("requirements", 5, "requirements: expected a requirement text (e.g. 'peak<=500'), a Requirement or "
                                "a tuple of them, got 5"),
            ("requirements", ["peak<=500", 3], "requirements: expected a requirement text"),
            ("scenarios", "23", "scenarios: expected a scenario number or a tuple of them, e.g. (2,) or (2, 3), "
                                "got '23'"),
            ("scenarios", [2.0], "scenarios: expected a scenario number or a tuple of them"),
            ("scenarios", True, "scenarios: expected a scenario number or a tuple of them")):
        with pytest.raises(ProblemError) as err:
            Problem(**{field_name: value})
        assert str(err.value).startswith(says) and err.value.field == field_name, str(err.value)
