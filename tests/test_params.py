import math

import pytest

from model import DeltaParams, ParamsError


def test_defaults_are_the_papers():
    p = DeltaParams()
    assert (p.m1, p.m2, p.mp, p.R, p.r, p.L1, p.L2, p.g) == (0.416, 0.39, 0.3, 0.266, 0.04, 0.3, 0.8, 9.81)
    assert p.m_b == pytest.approx(0.195)
    assert p.I_ly == pytest.approx(0.416 * 0.3**2 / 3)
    assert p.I_ly == pytest.approx(0.01248)
    assert p.m_load == 0.0
    assert p.platform_mass == pytest.approx(0.3 + 3 * 0.195)


def test_yaml_round_trip(tmp_path):
    p = DeltaParams(m_load=0.25, I_ly=0.02)
    path = tmp_path / "p.yaml"
    p.to_yaml(path)
    assert DeltaParams.from_yaml(path) == p


def test_frozen():
    with pytest.raises(AttributeError):
        DeltaParams().m1 = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"m1": 0.0}, "m1"),
        ({"mp": -1.0}, "mp"),
        ({"L1": -0.3}, "L1"),
        ({"L2": 0.0}, "L2"),
        ({"I_ly": -1.0}, "I_ly"),
        ({"m_load": -0.1}, "m_load"),
        ({"R": 0.03}, "R"),
        ({"R": 0.04}, "R"),
        ({"L2": 0.2}, "L2"),  # shorter than R - r: cannot be assembled
        ({"m2": math.nan}, "m2"),
        ({"g": "heavy"}, "g"),
    ],
)
def test_bad_values_name_the_field(kw, field):
    with pytest.raises(ParamsError, match=rf"^{field}:"):
        DeltaParams(**kw)


def test_unknown_key_in_yaml(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("m1: 0.4\nmass_of_moon: 7.3e22\n")
    with pytest.raises(ParamsError, match="mass_of_moon"):
        DeltaParams.from_yaml(path)


def test_nan_in_yaml(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("L1: .nan\n")
    with pytest.raises(ParamsError, match="^L1:"):
        DeltaParams.from_yaml(path)
