"""Unit strings -> SI, checked against hand-computed conversions."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from tdem.errors import SceneError
from tdem.units import to_si, to_si_vector

G0 = 9.80665  # standard gravity, m/s^2 (defines gram-force)


@pytest.mark.parametrize(
    "text, dimension, expected",
    [
        ("0.78 mm", "m", 0.78e-3),
        ("500 mm/min", "m/s", 0.5 / 60.0),
        ("4.61e7 N/m^3", "N/m^3", 4.61e7),
        ("2e-7 s", "s", 2e-7),
        ("1028 kg/m^3", "kg/m^3", 1028.0),
        ("4.56 MPa", "Pa", 4.56e6),
        ("9.81 m/s^2", "m/s^2", 9.81),
        ("30 deg", "dimensionless", math.pi / 6.0),
        ("10 kN", "N", 1.0e4),
        ("25 gf", "N", 0.025 * G0),
        ("2 kgf", "N", 2.0 * G0),
        ("0.5 g", "kg", 0.5e-3),
        ("1 rad/s", "rad/s", 1.0),
        ("60 rpm", "rad/s", 2.0 * math.pi),
        ("15 mm", "[length]", 0.015),
        ("3 um", "m", 3e-6),
        ("2e-7", "s", 2e-7),  # a number in a string carries no unit: SI
    ],
)
def test_unit_strings_convert_to_si(text, dimension, expected):
    assert to_si(text, dimension, "k in x.toml") == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("value", [0, 3, 2.5e-7, -1.25])
def test_plain_numbers_are_taken_as_si(value):
    assert to_si(value, "s", "k") == float(value)
    assert isinstance(to_si(value, "m", "k"), float)


def test_wrong_dimension_names_key_file_and_expected_unit():
    with pytest.raises(SceneError) as info:
        to_si("2 mm", "s", "simulation.dt in scenes/x.toml")
    assert str(info.value) == (
        "simulation.dt in scenes/x.toml: '2 mm' has units of length, expected time (s), e.g. '2e-7 s'"
    )


@pytest.mark.parametrize(
    "value, fragment",
    [
        ("3 parsecs_per_fortnight", "cannot be read"),
        ("abc", "cannot be read"),
        ("", "is empty"),
        ("1 kg", "has units of mass"),
        ("nan m", "not a finite number"),
        (True, "is a boolean"),
        ([1.0], "is a list"),
        ({"a": 1}, "is a table"),
    ],
)
def test_bad_values_raise_scene_error(value, fragment):
    with pytest.raises(SceneError) as info:
        to_si(value, "m", "bodies.0.radii in x.toml")
    message = str(info.value)
    assert fragment in message
    assert message.startswith("bodies.0.radii in x.toml: ")
    assert "\n" not in message


def test_unknown_dimension_is_a_programming_error():
    with pytest.raises(ValueError):
        to_si(1.0, "furlongs_per_blorp", "k")


def test_vectors_accept_mixed_items_and_shared_unit():
    assert to_si_vector([0, "1 mm", 2.0], "m", "p") == pytest.approx((0.0, 1e-3, 2.0))
    assert to_si_vector("[0, 0, -9.81] m/s^2", "m/s^2", "g") == pytest.approx((0.0, 0.0, -9.81))
    assert to_si_vector("(1, 2) mm", "m", "size", length=2) == pytest.approx((1e-3, 2e-3))
    assert to_si_vector([1, 2, 3], "dimensionless", "n") == (1.0, 2.0, 3.0)


def test_vector_errors():
    with pytest.raises(SceneError, match=r"has 2 values, expected 3"):
        to_si_vector([0, 0], "m/s^2", "simulation.gravity in x.toml")
    with pytest.raises(SceneError, match=r"simulation.gravity in x.toml\[2\]: '1 s' has units of time"):
        to_si_vector([0, 0, "1 s"], "m/s^2", "simulation.gravity in x.toml")
    with pytest.raises(SceneError, match="is not a vector"):
        to_si_vector("0 0 1", "m", "walls.0.point in x.toml")
    with pytest.raises(SceneError, match="expected a list of 3"):
        to_si_vector(3.0, "m", "walls.0.point in x.toml")

# SI prefixes by their definition, independent of pint
PREFIX = {"": 1.0, "k": 1e3, "M": 1e6, "G": 1e9, "m": 1e-3, "u": 1e-6, "n": 1e-9}


# no subnormal magnitudes: in a process that has initialised Taichi's CPU runtime (a pytest-xdist
# worker that ran a simulation before this test), flush-to-zero is on for the main thread, and a
# subnormal intermediate of the conversion (1.1e-308 m x 1e-3 on the way to Gm) becomes 0. Found by
# CI on a clean clone; a length or pressure of 1e-308 has no physical meaning (tests/test_curve.py)
@settings(max_examples=60, deadline=None)
@given(
    magnitude=st.floats(min_value=-1e12, max_value=1e12, allow_nan=False, allow_infinity=False,
                        allow_subnormal=False),
    length_prefix=st.sampled_from(sorted(PREFIX)),
    pressure_prefix=st.sampled_from(sorted(PREFIX)),
)
def test_prefixed_units_scale_by_their_prefix(magnitude, length_prefix, pressure_prefix):
    assert to_si(f"{magnitude!r} {length_prefix}m", "m", "k") == pytest.approx(
        magnitude * PREFIX[length_prefix], rel=1e-12, abs=1e-300)
    assert to_si(f"{magnitude!r} {pressure_prefix}Pa", "Pa", "k") == pytest.approx(
        magnitude * PREFIX[pressure_prefix], rel=1e-12, abs=1e-300)
