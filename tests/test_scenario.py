"""Strict scenario loading (docs/formats.md, "Scenario file"): every malformed input is a
ScenarioError naming the key, overrides, and the TOML writer's round trip."""
from __future__ import annotations

import copy
import math
import pathlib
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from twin.errors import ScenarioError
from twin.core.scenario import (THETA_RANGE, Scenario, apply_override, from_dict, load_scenario,
                           parse_value, read_toml, to_toml)

try:                                   # tests/ as a package or as a plain directory
    from tests.conftest import JOINT_RANGE_DEG
    from tests.junk import insert_junk
except ImportError:                    # pragma: no cover
    from conftest import JOINT_RANGE_DEG
    from junk import insert_junk

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENARIO_FILES = sorted([*(ROOT / "scenarios" / "paper").glob("*.toml"),
                         *(ROOT / "scenarios" / "examples").glob("*.toml")])  # not sweeps/

VALID = {
    "name": "short-sine_1",
    "description": "a valid scenario the tests mutate",
    "sim": {"duration": 0.2, "dt_physics": 0.005, "dt_control": 0.01, "x0": [0.5, 0.0],
            "seed": 3},
    "reference": {"kind": "sine", "amplitude": 0.5, "omega": math.pi},
    "controller": {"kind": "tsmc_sat", "c": 15.0, "k": 5.0, "delta": 0.05},
    "plant": {"mu": 0.15, "load_mass": 20.0, "mesh": "paper"},
    "sensors": {"encoder_step_deg": 1e-4, "velocity": "estimate"},
    "metrics": {"settle_time": 0.1},
    "disturbance": {"kind": "sine", "amplitude": 5.0, "omega": 10.0, "offset": 1.0,
                    "start": 0.05},
    "expect": {"status": "ok", "max_abs_error": {"lt": 1.0}},
}


def valid() -> dict:
    return copy.deepcopy(VALID)


def mutated(path: str, value) -> dict:
    """VALID with ``section.key`` set to value (``value is DELETE``: removed)."""
    d = valid()
    *head, last = path.split(".")
    t = d
    for k in head:
        t = t.setdefault(k, {})
    if value is DELETE:
        del t[last]
    else:
        t[last] = value
    return d


DELETE = object()


def where_of(raw: dict) -> str:
    with pytest.raises(ScenarioError) as ei:
        from_dict(raw, "f.toml")
    err = ei.value
    assert err.file == "f.toml"
    assert str(err) == f"f.toml: {err.where}: {err.why}"
    assert "\n" not in str(err)
    return err.where


# ---- the valid file --------------------------------------------------------------------------

def test_valid_scenario_loads_into_typed_sections():
    sc = from_dict(valid(), "f.toml")
    assert isinstance(sc, Scenario)
    assert sc.sim.duration == 0.2 and sc.sim.n_sub == 2 and sc.sim.n_steps == 40
    assert sc.sim.x0 == (0.5, 0.0)
    assert sc.reference.kind == "sine" and sc.reference.theta0 == 0.5
    assert sc.controller.kind == "tsmc_sat" and sc.controller.params == {"c": 15.0, "k": 5.0,
                                                                          "delta": 0.05}
    assert sc.plant.mu == 0.15 and sc.plant.load_arm is None
    assert sc.disturbance.kind == "sine" and sc.disturbance.start == 0.05
    assert sc.expect == {"status": "ok", "max_abs_error": {"lt": 1.0}}
    assert sc.source == "f.toml"


def test_minimal_scenario_takes_the_documented_defaults():
    sc = from_dict({"name": "m"})
    assert sc.sim.dt_physics == 0.005 and sc.sim.dt_control == 0.01 and sc.sim.seed == 0
    assert sc.reference.kind == "hold" and sc.controller.kind == "open_loop"
    assert sc.sensors.velocity == "estimate" and sc.metrics.settle_time == 0.0
    assert sc.disturbance.kind == "none" and sc.expect == {}


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_shipped_scenario_file_loads(path):
    sc = load_scenario(path)
    assert sc.name and sc.source == str(path)


@pytest.mark.parametrize("name", ["a b", "a\n", "run!", "a/b", "ä", ""])
def test_name_pattern_rejects_partial_matches(name):
    from twin.core.scenario import NAME_RE
    # sweep.py uses NAME_RE.match, the loader fullmatch: both must reject these
    assert not NAME_RE.match(name) and not NAME_RE.fullmatch(name)


def test_x0_at_the_ends_of_the_joint_range_is_accepted():
    lo, hi = THETA_RANGE
    assert (lo, hi) == pytest.approx(tuple(math.radians(x) for x in JOINT_RANGE_DEG))
    for th in (lo, hi, 0.0):
        assert from_dict(mutated("sim.x0", [th, 0.0])).sim.x0[0] == th


# ---- malformed files: ScenarioError naming the key -------------------------------------------

BAD = [
    # (id, key path, value, expected where)
    ("unknown_section", "simulation", {"duration": 1.0}, "simulation"),
    ("unknown_key_sim", "sim.durations", 1.0, "sim.durations"),
    ("unknown_key_reference", "reference.amplitudes", 1.0, "reference.amplitudes"),
    ("unknown_key_plant", "plant.friction", 0.1, "plant.friction"),
    ("unknown_key_sensors", "sensors.noise", 0.1, "sensors.noise"),
    ("unknown_key_metrics", "metrics.settle", 0.1, "metrics.settle"),
    ("unknown_key_disturbance", "disturbance.phase", 0.1, "disturbance.phase"),
    ("unknown_key_expect", "expect.max_error", {"lt": 1.0}, "expect.max_error"),
    ("unknown_expect_op", "expect.max_abs_error", {"below": 1.0}, "expect.max_abs_error.below"),
    ("string_for_number", "sim.dt_control", "0.01", "sim.dt_control"),
    ("bool_for_number", "plant.mu", True, "plant.mu"),
    ("bool_for_integer", "sim.seed", False, "sim.seed"),
    ("float_for_integer", "sim.seed", 1.5, "sim.seed"),
    ("huge_integer", "sim.seed", 2**70, "sim.seed"),
    ("huge_integer_number", "plant.load_mass", 10**400, "plant.load_mass"),
    ("nan", "plant.mu", math.nan, "plant.mu"),
    ("minus_inf", "sim.duration", -math.inf, "sim.duration"),   # inf: tests/test_unbounded.py
    ("nan_in_list", "sim.x0", [math.nan, 0.0], "sim.x0[0]"),
    ("nan_controller_param", "controller.c", math.nan, "controller.c"),
    ("inf_controller_list", "controller.theta_p0", [1.0, -math.inf], "controller.theta_p0[1]"),
    ("negative_duration", "sim.duration", -1.0, "sim.duration"),
    ("zero_duration", "sim.duration", 0.0, "sim.duration"),
    ("duration_below_one_step", "sim.duration", 1e-300, "sim.duration"),
    ("absurd_duration", "sim.duration", 1e300, "sim.duration"),
    ("duration_not_whole_steps", "sim.duration", 0.2001, "sim.duration"),
    ("dt_control_not_multiple", "sim.dt_control", 0.0125, "sim.dt_control"),
    ("dt_control_below_dt_physics", "sim.dt_control", 0.001, "sim.dt_control"),
    ("negative_dt_physics", "sim.dt_physics", -0.005, "sim.dt_physics"),
    ("x0_above_range", "sim.x0", [1.0, 0.0], "sim.x0"),
    ("x0_below_range", "sim.x0", [-2.1, 0.0], "sim.x0"),
    ("x0_wrong_length", "sim.x0", [0.0], "sim.x0"),
    ("x0_not_a_list", "sim.x0", 0.0, "sim.x0"),
    ("section_not_a_table", "sim", 5, "sim"),
    ("missing_name", "name", DELETE, "name"),
    ("name_not_a_string", "name", 7, "name"),
    ("name_with_space", "name", "my run", "name"),
    ("name_with_slash", "name", "../etc", "name"),
    ("name_with_trailing_newline", "name", "run\n", "name"),
    ("empty_name", "name", "", "name"),
    ("unknown_reference_kind", "reference.kind", "ramp", "reference.kind"),
    ("sine_without_omega", "reference.omega", DELETE, "reference.omega"),
    ("controller_kind_not_string", "controller.kind", 3, "controller.kind"),
    ("controller_param_not_toml", "controller.c", None, "controller.c"),
    ("bad_nominal", "controller.nominal", "true", "controller.nominal"),
    ("bad_mesh", "plant.mesh", "exact", "plant.mesh"),
    ("negative_mass", "plant.load_mass", -1.0, "plant.load_mass"),
    ("lead_angle_90", "plant.lambda_deg", 90.0, "plant.lambda_deg"),
    ("bool_option_as_number", "plant.load_inertia", 1, "plant.load_inertia"),
    ("bad_velocity_kind", "sensors.velocity", "kalman", "sensors.velocity"),
    ("negative_encoder_step", "sensors.encoder_step_deg", -1e-4, "sensors.encoder_step_deg"),
    ("settle_after_end", "metrics.settle_time", 0.2, "metrics.settle_time"),
    ("bad_disturbance_kind", "disturbance.kind", "impulse", "disturbance.kind"),
    ("key_of_another_disturbance_kind", "disturbance.std", 1.0, "disturbance.std"),
    ("bad_expect_status", "expect.status", "fine", "expect.status"),
    ("expect_bound_string", "expect.max_abs_error", {"lt": "small"}, "expect.max_abs_error.lt"),
    ("expect_empty_bound", "expect.max_abs_error", {}, "expect.max_abs_error"),
]


@pytest.mark.parametrize("path,value,where", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_malformed_scenario_raises_scenario_error_naming_the_key(path, value, where):
    assert where_of(mutated(path, value)) == where


def test_random_disturbance_keys_checked_in_their_kind():
    raw = mutated("disturbance", {"kind": "random", "std": -1.0})
    assert where_of(raw) == "disturbance.std"
    raw = mutated("disturbance", {"kind": "steps", "torque": [[0.1, 1.0], [0.1, 2.0]]})
    assert where_of(raw) == "disturbance.torque[1]"


def test_error_message_says_why():
    with pytest.raises(ScenarioError) as ei:
        from_dict(mutated("sim.dt_control", 0.0125), "f.toml")
    assert "integer multiple of dt_physics" in ei.value.why
    with pytest.raises(ScenarioError) as ei:
        from_dict(mutated("sim.x0", [1.0, 0.0]), "f.toml")
    assert "range" in ei.value.why
    with pytest.raises(ScenarioError) as ei:
        from_dict(mutated("simulation", {}), "f.toml")
    assert "unknown section" in ei.value.why


# ---- properties: the parser rejects every malformed input cleanly ----------------------------

def _leaf_paths(d, prefix=()):
    for k, v in d.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _leaf_paths(v, prefix + (k,))


PATHS = list(_leaf_paths(VALID))
EXTRA_PATHS = [("bogus",), ("sim", "bogus"), ("controller", "bogus"), ("plant", "J_g0"),
               ("reference", "phase"), ("disturbance", "torque"), ("expect", "chattering")]

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(min_value=-2**80, max_value=2**80),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.sampled_from(["sine", "step", "hold", "fsmc", "pid", "open_loop", "steps", "random",
                     "ok", "diverged", "paper", "ideal", "model", "plant", ""]),
)
junk = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6)


junk_edits = st.lists(st.tuples(st.sampled_from(PATHS + EXTRA_PATHS), junk), min_size=1,
                      max_size=3)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(junk_edits)
def test_from_dict_either_loads_or_raises_scenario_error(edits):
    raw = valid()
    for path, value in edits:
        insert_junk(raw, path, value)
    try:
        sc = from_dict(raw, "junk.toml")
    except ScenarioError as e:
        assert e.file == "junk.toml" and e.where and e.why
        return
    # what loads must also write and load back to the same scenario
    again = from_dict(tomllib.loads(to_toml(sc.to_dict())), "junk.toml")
    assert again == sc


# ---- the TOML writer -------------------------------------------------------------------------

def test_to_toml_round_trips_the_scenario():
    sc = from_dict(valid())
    text = to_toml(sc.to_dict())
    assert from_dict(tomllib.loads(text)) == sc


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=30))
def test_to_toml_writes_any_description_readably(text):
    raw = valid()
    raw["description"] = text
    sc = from_dict(raw)
    assert tomllib.loads(to_toml(sc.to_dict()))["description"] == text


def test_to_dict_fills_every_default():
    sc = from_dict({"name": "m", "reference": {"kind": "step", "value": 0.1}})
    d = sc.to_dict()
    assert set(d["sim"]) == {"duration", "dt_physics", "dt_control", "x0", "seed"}
    assert d["reference"] == {"kind": "step", "value": 0.1, "at": 0.0}
    assert set(d["sensors"]) == {"encoder_step_deg", "velocity"}
    assert d["metrics"] == {"settle_time": 0.0}
    assert d["disturbance"] == {"kind": "none"}


# ---- files and --set overrides ---------------------------------------------------------------

def test_read_toml_missing_file_is_a_scenario_error(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as ei:
        read_toml(p)
    assert ei.value.file == str(p) and "not found" in ei.value.why


def test_read_toml_malformed_file_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\n[sim\nduration = 1\n')
    with pytest.raises(ScenarioError) as ei:
        read_toml(p)
    assert ei.value.file == str(p) and ei.value.where == "TOML"


def test_read_toml_directory_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError):
        read_toml(tmp_path)


@pytest.mark.parametrize("text,value", [
    ("0.1", 0.1), ("3", 3), ("-2e-3", -2e-3), ("true", True), ('"fsmc"', "fsmc"),
    ("tsmc_sat", "tsmc_sat"), ("[0.2, 0.0]", [0.2, 0.0]), ("{lt = 1e-3}", {"lt": 1e-3}),
    ("[[0.0, 1.0], [0.5, -1.0]]", [[0.0, 1.0], [0.5, -1.0]]), ("1\nx = 2", "1\nx = 2"),
])
def test_set_value_is_parsed_as_toml_else_taken_as_a_string(text, value):
    assert parse_value(text) == value


def test_set_overrides_numbers_strings_and_lists(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(to_toml(valid()))
    sc = load_scenario(p, ["sim.duration=0.4", "controller.kind=tsmc_sign",
                           "controller.delta=0.1", "sim.x0=[0.1, 0.0]", "plant.mu = 0.1",
                           "name=other", "sensors.velocity=ideal"])
    assert sc.sim.duration == 0.4 and sc.sim.x0 == (0.1, 0.0) and sc.plant.mu == 0.1
    assert sc.controller.kind == "tsmc_sign" and sc.controller.params["delta"] == 0.1
    assert sc.name == "other" and sc.sensors.velocity == "ideal"


def test_set_override_creates_a_missing_section(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('name = "n"\n')
    sc = load_scenario(p, {"metrics.settle_time": 1.0})
    assert sc.metrics.settle_time == 1.0


def test_set_override_is_validated_like_the_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(to_toml(valid()))
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p, ["sim.dt_control=nan"])
    assert ei.value.where == "sim.dt_control" and ei.value.file == str(p)


@pytest.mark.parametrize("item,where", [
    ("sim.duration", "--set"), ("sim.duration 1", "--set"), ("a.b.c=1", "a.b.c"),
    (".x=1", ".x"), ("sim.=1", "sim."), ("=1", "--set"), ("name.x=1", "name"),
])
def test_bad_set_syntax_raises_scenario_error(tmp_path, item, where):
    p = tmp_path / "s.toml"
    p.write_text(to_toml(valid()))
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p, [item])
    assert ei.value.where == where and ei.value.file == str(p)


def test_apply_override_into_a_non_table_is_an_error():
    raw = {"name": "n", "sim": 3}
    with pytest.raises(ScenarioError):
        apply_override(raw, "sim.duration", 1.0)
