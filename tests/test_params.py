"""Params: the thesis defaults, validation with field names, TOML round trip."""

import math

import pytest

from sim import Params
from sim.params import TUNED_B1, TUNED_B2


def test_thesis_defaults_follow_table_2_1_and_eq_5_2() -> None:
    p = Params.thesis()
    assert (p.m1, p.l1, p.d1, p.r1, p.m2, p.r2, p.h12) == (
        0.064,
        0.204,
        0.1705,
        0.0173,
        0.0327,
        0.010,
        0.0243,
    )
    # Table 2.1 prints d1 = 170.5 mm although l1 - 2 r1 = 169.4 mm; the print is kept
    assert p.l1 - 2 * p.r1 == pytest.approx(0.1694)
    assert p.I1 == 8.860e-4
    assert pytest.approx(1.308e-6, rel=1e-3) == p.I2  # printed value of (5.2)
    assert (p.b1, p.b2) == (TUNED_B1, TUNED_B2)
    assert pytest.approx(0.0273) == p.R
    assert p.restitution == 0.2


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"m2": -0.01}, "m2"),
        ({"m1": 0.0}, "m1"),
        ({"I1": math.nan}, "I1"),
        ({"r2": math.inf}, "r2"),
        ({"b1": -1e-4}, "b1"),
        ({"restitution": 1.5}, "restitution"),
        ({"g": "9.8"}, "g"),
        ({"bilateral": 1}, "bilateral"),
        ({"rolling_radius": 0.02}, "rolling_radius"),
    ],
)
def test_invalid_values_raise_value_error_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"Params\.{field}\b"):
        Params.thesis().replace(**changes)
    with pytest.raises(ValueError, match=rf"Params\.{field}\b"):
        Params.from_dict(changes)


def test_unknown_key_is_named() -> None:
    with pytest.raises(ValueError, match=r"unknown key.*mass_ball"):
        Params.from_dict({"mass_ball": 0.03})


def test_toml_round_trip(tmp_path) -> None:
    p = Params.thesis().replace(m2=0.0291, b2=1.5e-5, bilateral=True, restitution=0.35)
    path = tmp_path / "rig.toml"
    p.to_toml(path)
    assert Params.from_toml(path) == p
    # a [params] table and a partial file (missing fields take the thesis values)
    path.write_text("[params]\nm2 = 0.05\n")
    assert Params.from_toml(path) == Params.thesis().replace(m2=0.05)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("m2 = = 3\n", "not valid TOML"),
        ("m2 = -1.0\n", r"Params\.m2"),
        ("r3 = 1.0\n", r"unknown key.*r3"),
        ('m1 = "heavy"\n', r"Params\.m1"),
    ],
)
def test_bad_toml_raises_value_error(tmp_path, text: str, match: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        Params.from_toml(path)
