"""Property-based tests of the parsers: any input gives a valid object or one
``InputError`` line, never another exception."""

import json
import math
import tempfile
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import apfjax
from apfjax.errors import InputError
from apfjax.generators import GENERATORS, check_args
from apfjax.sweep.spec import load_sweep, parse_sweep

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**30), max_value=10**30), st.integers(),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from([0, 1, -1, 0.5, 2.0, 1e300, 1e-300, 10**400, "paper", "random", "adaptive", "reset", "\u202e", "\x00"]),
)
json_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                            st.dictionaries(st.text(max_size=8), inner, max_size=5)),
                           max_leaves=25)


def number():
    return st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(), st.sampled_from([0, 0.5, 1e39, 10**400]))


def point():
    return st.one_of(st.lists(number(), min_size=2, max_size=2), json_values)


scenario_records = st.fixed_dictionaries(
    {"start": point(), "goal": point(), "robot_radius": st.one_of(number(), json_values),
     "obstacles": st.one_of(st.lists(st.lists(number(), min_size=3, max_size=4), max_size=4), json_values)},
    optional={"name": st.one_of(st.text(max_size=20), json_values), "extra": json_values},
)


def one_line_error(exc: InputError) -> None:
    text = str(exc)
    assert text and "\n" not in text and len(text) <= 700, text


def _write(data: bytes) -> Path:
    fd, name = tempfile.mkstemp(suffix=".json")
    Path(name).write_bytes(data)
    return Path(name)


@SETTINGS
@given(st.one_of(st.lists(scenario_records, max_size=4), json_values))
def test_scenario_records_parse_or_fail_in_one_line(records):
    try:
        scenarios = apfjax.Scenarios.from_records(records, source="hyp")
    except InputError as exc:
        one_line_error(exc)
        return
    assert len(scenarios) == len(records)
    assert all(math.isfinite(v) for v in scenarios.start.ravel()) and (scenarios.robot_radius >= 0).all()


@SETTINGS
@given(st.one_of(json_values.map(lambda v: json.dumps(v).encode()),
                 st.lists(scenario_records, max_size=3).map(lambda r: json.dumps({"scenarios": r}).encode()),
                 st.binary(max_size=64)))
def test_scenario_files_load_or_fail_in_one_line(data):
    path = _write(data)
    try:
        apfjax.load_scenarios(path)
    except InputError as exc:
        one_line_error(exc)
        assert str(path) in str(exc)
    finally:
        path.unlink()


grid_values = st.one_of(
    st.lists(st.one_of(number(), st.text(max_size=8), st.booleans()), max_size=4),
    st.fixed_dictionaries({"start": number(), "stop": number(), "num": st.one_of(st.integers(-3, 2000), number())},
                          optional={"scale": st.sampled_from(["linear", "log", "cubic"])}),
    json_values,
)
param_names = st.sampled_from([*apfjax.NUMERIC_FIELDS, "K", "restore", "variant", "colour"])
sources = st.lists(st.one_of(
    st.fixed_dictionaries({"generator": st.sampled_from([*GENERATORS, "nope"])},
                          optional={"count": st.one_of(st.integers(-2, 5), number()), "seed": st.integers(),
                                    "obstacle_radius": number(), "obstacles": json_values}),
    st.fixed_dictionaries({"file": st.one_of(st.text(max_size=8), json_values)}),
    json_values,
), max_size=2)
sweeps = st.fixed_dictionaries(
    {"scenarios": sources},
    optional={"name": st.one_of(st.text(max_size=12), json_values), "max_steps": st.one_of(st.integers(), number(), json_values),
              "dtype": st.sampled_from(["float32", "float64", "float16"]),
              "params": st.dictionaries(param_names, st.one_of(number(), st.text(max_size=8)), max_size=3),
              "grid": st.dictionaries(param_names, grid_values, max_size=3),
              "heatmap": st.one_of(st.dictionaries(st.sampled_from(["x", "y", "z"]), st.text(max_size=6), max_size=2), json_values),
              "surprise": json_values},
)


@SETTINGS
@given(st.one_of(sweeps, json_values))
def test_sweep_tables_parse_or_fail_in_one_line(data):
    folder = Path(tempfile.mkdtemp())
    try:
        spec = parse_sweep(data if isinstance(data, dict) else {"x": data}, folder / "h.toml")
    except InputError as exc:
        one_line_error(exc)
        return
    assert spec.grid_size >= 1 and (spec.max_steps is None or 1 <= spec.max_steps)


def _toml_bytes(data) -> bytes:
    try:
        return tomli_w.dumps(data).encode()
    except (TypeError, ValueError):
        return b"[broken"


@SETTINGS
@given(st.one_of(sweeps.map(_toml_bytes), st.binary(max_size=64), st.text(max_size=64).map(str.encode)))
def test_sweep_files_load_or_fail_in_one_line(data):
    folder = Path(tempfile.mkdtemp())
    path = folder / "h.toml"
    path.write_bytes(data)
    try:
        load_sweep(path)
    except InputError as exc:
        one_line_error(exc)
        assert str(path) in str(exc)


@SETTINGS
@given(st.sampled_from(sorted(GENERATORS)), st.dictionaries(st.sampled_from(["count", "seed", "radius", "obstacles", "width",
                                                                              "gap", "arena", "margin", "robot_radius", "bogus"]),
                                                              st.one_of(number(), json_values), max_size=3))
def test_generator_arguments_check_or_fail_in_one_line(name, args):
    try:
        check_args(name, args)
    except InputError as exc:
        one_line_error(exc)


@pytest.mark.parametrize("depth", [100_000])
def test_deep_nesting_is_one_line(tmp_path, depth):
    (tmp_path / "deep.json").write_text("[" * depth + "]" * depth)
    (tmp_path / "deep.toml").write_text("x = " + "[" * depth + "]" * depth)
    with pytest.raises(InputError, match="nested too deeply"):
        apfjax.load_scenarios(tmp_path / "deep.json")
    with pytest.raises(InputError) as info:
        load_sweep(tmp_path / "deep.toml")
    one_line_error(info.value)
