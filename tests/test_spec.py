"""The TOML model spec (FORMATS.md, "Body model spec" and "Command line").

Every bad spec is rejected with a one-line :class:`SpecError` that names the file and the offending field; the
built-in models load and are anatomically sane (sizes, heights, left/right symmetry, joint signs).
Segment-level checks go through ``kinefuse.model.spec.load_spec``; sensor-level checks through
``kinefuse.sensors.load_model``; the command line must turn the same errors into exit status 2 and one line on
stderr, without a traceback.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinefuse.model.kinematics import forward, point
from kinefuse.model.spec import BUILTIN_MODELS, SpecError, load_spec

# --------------------------------------------------------------------------------------------- helpers
# A small valid spec, kept as TOML literals (key -> value text) so that every case is a TOML file on disk.
BASE_SEGMENTS: list[dict[str, str]] = [
    {"name": '"trunk"', "parent": '"world"', "joint": '"free"', "offset": "[0.0, 0.0, 1.0]"},
    {"name": '"upperarm"', "parent": '"trunk"', "joint": '"ball"', "offset": "[0.0, -0.2, 0.3]",
     "offset_std": "0.03"},
    {"name": '"forearm"', "parent": '"upperarm"', "joint": '"euler"', "sequence": '"yz"',
     "coords": '["flex", "pron"]', "offset": "[0.0, 0.0, -0.3]", "offset_std": "0.03"},
    {"name": '"hand"', "parent": '"forearm"', "joint": '"axis2"', "offset": "[0.0, 0.0, -0.27]"},
]
BASE_SENSORS: list[dict[str, str]] = [
    {"name": '"hand_pose"', "type": '"pose"', "segment": '"hand"', "position": "[0.05, 0.0, 0.0]",
     "position_std": "0.03", "rotation": "[0.0, 0.0, 0.0]", "rotation_std": "0.05",
     "noise": "{ position = 0.002, rotation = 0.01 }"},
    {"name": '"m1"', "type": '"marker"', "segment": '"upperarm"', "position": "[0.0, -0.05, -0.15]",
     "position_std": "0.02", "noise": "0.005"},
    {"name": '"elbow_gonio"', "type": '"goniometer"', "joint": '"forearm"', "coord": '"flex"', "gain": "1.0",
     "gain_std": "0.05", "bias": "0.0", "bias_std": "0.05", "noise": "0.01"},
]
SPEC_FILE = "kf_spec.toml"


def _apply(tables: list[dict[str, str]], changes) -> list[dict[str, str]]:
    """``changes``: {index: {key: literal, or None to delete}}, or a function of the list."""
    tables = copy.deepcopy(tables)
    if callable(changes):
        return changes(tables)
    for i, kv in (changes or {}).items():
        for key, value in kv.items():
            if value is None:
                tables[i].pop(key, None)
            else:
                tables[i][key] = value
    return tables


def render(segments=None, sensors=(), model: str | None = 'name = "t"', head: str = "", tail: str = "") -> str:
    """TOML text of a spec: top-level keys, [model], [[segments]], [[sensors]], then ``tail``."""
    segments = BASE_SEGMENTS if segments is None else segments
    out = [head] if head else []
    if model is not None:
        out += ["[model]", model, ""]
    for kind, tables in (("segments", segments), ("sensors", sensors)):
        for t in tables:
            out.append(f"[[{kind}]]")
            out += [f"{k} = {v}" for k, v in t.items()]
            out.append("")
    if tail:
        out.append(tail)
    return "\n".join(out) + "\n"


def write(tmp_path: Path, text: str, name: str = SPEC_FILE) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def expect_error(source, field: str | None, *fragments: str, loader=load_spec, name: str | None = None) -> str:
    """Loading ``source`` raises a one-line SpecError naming the file (``name``) and ``field``."""
    with pytest.raises(SpecError) as info:
        loader(source)
    msg = str(info.value)
    assert msg.strip(), "empty message"
    assert "\n" not in msg and "\r" not in msg, f"message is not one line: {msg!r}"
    name = Path(str(source)).name if name is None else name
    assert name in msg, f"message does not name the file {name!r}: {msg!r}"
    if field is not None:
        assert f": {field}: " in msg, f"message does not name the field {field!r}: {msg!r}"
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    return msg


def load_model(source):
    """``kinefuse.sensors.load_model``, imported late so that the segment tests run without it."""
    from kinefuse.sensors import load_model as _load_model

    return _load_model(source)


# ------------------------------------------------------------------------------------------ segment errors
FA = "segments[2] ('forearm')"
UA = "segments[1] ('upperarm')"
HAND = "segments[3] ('hand')"


def _swap_12(t):
    t[1], t[2] = t[2], t[1]
    return t


SEGMENT_CASES = [
    # parents
    ("unknown_parent", {2: {"parent": '"uperarm"'}}, f"{FA}.parent", "uperarm"),
    ("parent_after_child", _swap_12, "segments[1] ('forearm').parent", "after"),
    ("own_parent", {1: {"parent": '"upperarm"'}}, f"{UA}.parent", None),
    ("parent_int", {1: {"parent": "3"}}, f"{UA}.parent", None),
    # names
    ("duplicate_name", {3: {"name": '"upperarm"'}}, "segments[3] ('upperarm').name", "duplicate"),
    ("dotted_name", {1: {"name": '"upper.arm"'}}, "segments[1] ('upper.arm').name", "dot"),
    ("name_with_space", {1: {"name": '"upper arm"'}}, "segments[1] ('upper arm').name", None),
    ("empty_name", {1: {"name": '""'}}, "segments[1] ('').name", None),
    ("missing_name", {0: {"name": None}}, "segments[0].name", None),
    ("name_not_string", {0: {"name": "3"}}, "segments[0].name", None),
    ("reserved_world", {0: {"name": '"world"'}}, "segments[0] ('world').name", "reserved"),
    # joints
    ("unknown_joint", {1: {"joint": '"balll"'}}, f"{UA}.joint", "balll"),
    ("missing_joint", {1: {"joint": None}}, f"{UA}.joint", None),
    ("joint_not_string", {1: {"joint": '["ball"]'}}, f"{UA}.joint", None),
    # vector lengths and kinds
    ("offset_2_values", {1: {"offset": "[0.0, 0.1]"}}, f"{UA}.offset", "3"),
    ("offset_4_values", {1: {"offset": "[0.0, 0.1, 0.2, 0.3]"}}, f"{UA}.offset", None),
    ("offset_scalar", {1: {"offset": "0.1"}}, f"{UA}.offset", None),
    ("offset_string", {1: {"offset": '"0 0 0.3"'}}, f"{UA}.offset", None),
    ("offset_bool", {1: {"offset": "[true, 0.0, 0.0]"}}, f"{UA}.offset", None),
    ("frame_2_values", {1: {"frame": "[0.0, 0.0]"}}, f"{UA}.frame", None),
    ("initial_2_values_ball", {1: {"initial": "[0.0, 0.0]"}}, f"{UA}.initial", None),
    ("initial_scalar_ball", {1: {"initial": "0.0"}}, f"{UA}.initial", None),
    ("initial_3_values_euler2", {2: {"initial": "[0.0, 0.0, 0.0]"}}, f"{FA}.initial", None),
    ("initial_std_2_values_ball", {1: {"initial_std": "[1.0, 1.0]"}}, f"{UA}.initial_std", None),
    ("offset_std_2_values", {1: {"offset_std": "[0.01, 0.01]"}}, f"{UA}.offset_std", None),
    ("offset_std_bool", {1: {"offset_std": "true"}}, f"{UA}.offset_std", None),
    # negative and non-finite numbers
    ("offset_nan", {1: {"offset": "[nan, 0.0, 0.3]"}}, f"{UA}.offset", "finite"),
    ("offset_inf", {1: {"offset": "[0.0, inf, 0.3]"}}, f"{UA}.offset", "finite"),
    ("offset_overflow", {1: {"offset": "[0.0, 0.0, 1e400]"}}, f"{UA}.offset", "finite"),
    ("frame_nan", {1: {"frame": "[0.0, nan, 0.0]"}}, f"{UA}.frame", None),
    ("initial_nan", {1: {"initial": "[0.0, nan, 0.0]"}}, f"{UA}.initial", None),
    ("initial_neg_inf", {2: {"initial": "[-inf, 0.0]"}}, f"{FA}.initial", None),
    ("offset_std_negative", {1: {"offset_std": "-0.01"}}, f"{UA}.offset_std", ">= 0"),
    ("offset_std_negative_component", {1: {"offset_std": "[0.01, -0.01, 0.01]"}}, f"{UA}.offset_std", None),
    ("offset_std_nan", {1: {"offset_std": "nan"}}, f"{UA}.offset_std", None),
    ("offset_std_inf", {1: {"offset_std": "inf"}}, f"{UA}.offset_std", None),
    ("offset_std_minus_inf", {1: {"offset_std": "[0.0, -inf, 0.0]"}}, f"{UA}.offset_std", None),
    ("initial_std_negative", {1: {"initial_std": "-0.5"}}, f"{UA}.initial_std", None),
    ("initial_std_nan", {1: {"initial_std": "nan"}}, f"{UA}.initial_std", None),
    ("initial_std_inf", {1: {"initial_std": "[1.0, inf, 1.0]"}}, f"{UA}.initial_std", None),
    ("jerk_std_zero", {1: {"jerk_std": "0.0"}}, f"{UA}.jerk_std", None),
    ("jerk_std_negative", {1: {"jerk_std": "-1.0"}}, f"{UA}.jerk_std", None),
    ("jerk_std_nan", {1: {"jerk_std": "nan"}}, f"{UA}.jerk_std", None),
    ("jerk_std_inf", {1: {"jerk_std": "inf"}}, f"{UA}.jerk_std", None),
    # unknown fields (typos)
    ("typo_ofset", {1: {"ofset": "[0.0, 0.0, 0.1]"}}, f"{UA}.ofset", "unknown"),
    ("typo_offset_sd", {1: {"offset_sd": "0.01"}}, f"{UA}.offset_sd", "unknown"),
    ("typo_intial", {2: {"intial": "[0.0, 0.0]"}}, f"{FA}.intial", "unknown"),
    # euler sequences and coordinate names
    ("euler_without_sequence", {2: {"sequence": None}}, f"{FA}.sequence", None),
    ("euler_bad_letter", {2: {"sequence": '"yw"'}}, f"{FA}.sequence", "yw"),
    ("euler_four_axes", {2: {"sequence": '"xyzx"'}}, f"{FA}.sequence", None),
    ("euler_empty_sequence", {2: {"sequence": '""'}}, f"{FA}.sequence", None),
    ("euler_upper_case", {2: {"sequence": '"YZ"'}}, f"{FA}.sequence", None),
    ("euler_sequence_not_string", {2: {"sequence": "3"}}, f"{FA}.sequence", None),
    ("euler_repeated_axis_without_coords", {2: {"sequence": '"zxz"', "coords": None}}, f"{FA}.coords", None),
    ("euler_yy_without_coords", {2: {"sequence": '"yy"', "coords": None}}, f"{FA}.coords", None),
    ("sequence_on_ball", {1: {"sequence": '"xyz"'}}, f"{UA}.sequence", None),
    ("coords_wrong_count", {1: {"coords": '["a", "b"]'}}, f"{UA}.coords", None),
    ("coords_not_list", {1: {"coords": '"a"'}}, f"{UA}.coords", None),
    ("coords_dotted", {1: {"coords": '["a.b", "c", "d"]'}}, f"{UA}.coords[0]", None),
    ("coords_repeated", {1: {"coords": '["a", "a", "b"]'}}, f"{UA}.coords", None),
    # hinge axes
    ("hinge_zero_axis", {3: {"joint": '"hinge"', "axis": "[0.0, 0.0, 0.0]"}}, f"{HAND}.axis", "nonzero"),
    ("hinge_axis_2_values", {3: {"joint": '"hinge"', "axis": "[0.0, 1.0]"}}, f"{HAND}.axis", None),
    ("hinge_axis_nan", {3: {"joint": '"hinge"', "axis": "[0.0, nan, 0.0]"}}, f"{HAND}.axis", None),
    ("axis_on_ball", {1: {"axis": "[0.0, 1.0, 0.0]"}}, f"{UA}.axis", None),
    # ranges
    ("range_wrong_count", {1: {"range": "[[-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range", None),
    ("range_low_above_high", {1: {"range": "[[1.0, -1.0], [-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range", None),
    ("range_empty_interval", {1: {"range": "[[0.5, 0.5], [-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range", None),
    ("range_flat", {3: {"joint": '"hinge"', "range": "[0.0, 1.2]"}}, f"{HAND}.range", None),
    ("range_triple", {1: {"range": "[[-1.0, 0.0, 1.0], [-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range", None),
    ("range_strings", {1: {"range": '[["a", "b"], [-1.0, 1.0], [-1.0, 1.0]]'}}, f"{UA}.range", None),
    ("range_nan", {1: {"range": "[[nan, 1.0], [-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range", None),
    ("range_not_list", {1: {"range": "1.0"}}, f"{UA}.range", None),
]


@pytest.mark.parametrize("changes, field, fragment", [c[1:] for c in SEGMENT_CASES],
                         ids=[c[0] for c in SEGMENT_CASES])
def test_segment_error(tmp_path, changes, field, fragment):
    path = write(tmp_path, render(_apply(BASE_SEGMENTS, changes)))
    expect_error(path, field, *([fragment] if fragment else []))


# Loader bugs a reviewer reported (fixed): unhashable names and parents, non-finite or boolean ranges, keys that
# would break the one-line message.
LOADER_BUGS = [
    pytest.param({1: {"parent": '["trunk"]'}}, f"{UA}.parent", id="parent_list_TypeError"),
    pytest.param({1: {"parent": "{ name = 'trunk' }"}}, f"{UA}.parent", id="parent_table_TypeError"),
    pytest.param({1: {"name": '["upperarm"]'}}, "segments[1].name", id="name_list_TypeError"),
    pytest.param({1: {"range": "[[-inf, inf], [-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range", id="range_inf_accepted"),
    pytest.param({1: {"range": "[[false, true], [-1.0, 1.0], [-1.0, 1.0]]"}}, f"{UA}.range",
                 id="range_bool_accepted"),
    pytest.param({1: {'"of\\nset"': "1.0"}}, None, id="key_with_newline_two_line_message"),
]


@pytest.mark.parametrize("changes, field", LOADER_BUGS)
def test_segment_error_loader_bugs(tmp_path, changes, field):
    path = write(tmp_path, render(_apply(BASE_SEGMENTS, changes)))
    try:
        load_spec(path)
    except SpecError as e:
        msg = str(e)
        assert "\n" not in msg and path.name in msg, msg
        assert field is None or f": {field}: " in msg, msg
    else:
        raise AssertionError("bad spec accepted")


@pytest.mark.parametrize("key, shown", [('"of\\nset"', "'of\\nset'"), ('"of.set"', "'of.set'"),
                                        ('"of set"', "'of set'"), ("ofset", "ofset")])
@pytest.mark.parametrize("where", ["segment", "model", "top", "sensor"])
def test_unknown_key_rendered_on_one_line(tmp_path, key, shown, where):
    """An unknown key is shown verbatim when it is a plain identifier, else quoted (repr)."""
    if where == "segment":
        text, field, loader = render(_apply(BASE_SEGMENTS, {1: {key: "1.0"}})), f"{UA}.{shown}", load_spec
    elif where == "model":
        text, field, loader = render(model=f'name = "t"\n{key} = 1.0'), f"model.{shown}", load_spec
    elif where == "top":
        text, field, loader = render(head=f"{key} = 1.0"), shown, load_spec
    else:
        text, field, loader = render(sensors=_apply(BASE_SENSORS, {1: {key: "1.0"}})), f"sensors[1] ('m1').{shown}", \
            load_model
    expect_error(write(tmp_path, text), field, "unknown", loader=loader)


@pytest.mark.parametrize("axis, expected", [
    ("[1e200, 1e200, 0.0]", (2 ** -0.5, 2 ** -0.5, 0.0)),
    ("[1e300, 0.0, -1e300]", (2 ** -0.5, 0.0, -(2 ** -0.5))),
    ("[0.0, 1e-200, 0.0]", (0.0, 1.0, 0.0)),
    ("[0.0, 0.0, 5e-324]", (0.0, 0.0, 1.0)),
    ("[3, 0, 4]", (0.6, 0.0, 0.8)),
])
def test_hinge_axis_extreme_magnitudes_normalised(tmp_path, axis, expected):
    """Huge and tiny (but nonzero) hinge axes are normalised without overflow or underflow."""
    segs = _apply(BASE_SEGMENTS, {3: {"joint": '"hinge"', "axis": axis}})
    got = load_spec(write(tmp_path, render(segs))).body.segments[3].joint.axis
    np.testing.assert_allclose(got, expected, rtol=1e-15, atol=1e-15)
    assert abs(np.linalg.norm(got) - 1.0) < 1e-15


@pytest.mark.parametrize("rng", ["[[-1e308, 1e308], [-1.0, 1.0], [-1.0, 1.0]]", "[[-1, 1], [-2, 2], [0, 3]]"])
def test_range_finite_extremes_and_integers_accepted(tmp_path, rng):
    segs = _apply(BASE_SEGMENTS, {1: {"range": rng}})
    seg = load_spec(write(tmp_path, render(segs))).body.segments[1]
    assert seg.range.shape == (3, 2) and seg.range.dtype == float


# ------------------------------------------------------------------------- model / top-level / file errors
@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(tail='[segment]\nname = "x"'), "segment"),
        (dict(head="estimaton = 1"), "estimaton"),
        (dict(model='name = "t"\ngravty = [0.0, 0.0, -9.81]'), "model.gravty"),
        (dict(model='name = "t.v2"'), "model.name"),
        (dict(model='name = "t"\ngravity = [0.0, -9.81]'), "model.gravity"),
        (dict(model='name = "t"\ngravity = [0.0, 0.0, nan]'), "model.gravity"),
        (dict(model='name = "t"\nmagnetic_field = [0.2, 0.0]'), "model.magnetic_field"),
        (dict(model='name = "t"\nmagnetic_field = [0.2, inf, -0.4]'), "model.magnetic_field"),
        (dict(model=None, head="model = 3"), "model"),
        (dict(head="sensors = 3"), "sensors"),
        (dict(head="estimation = 3"), "estimation"),
        (dict(segments=[]), "segments"),
    ],
    ids=["unknown_table", "unknown_top_key", "model_typo", "model_name_dotted", "gravity_2_values",
         "gravity_nan", "magnetic_field_2_values", "magnetic_field_inf", "model_not_table",
         "sensors_not_tables", "estimation_not_table", "no_segments"],
)
def test_model_error(tmp_path, kwargs, field):
    expect_error(write(tmp_path, render(**kwargs)), field)


def test_invalid_toml_names_line(tmp_path):
    text = '[model]\nname = "t"\n\n[[segments]]\njoint "free"\nname = "trunk"\n'  # line 5 lacks '='
    msg = expect_error(write(tmp_path, text), None, "line 5")
    assert "TOML" in msg


def test_invalid_toml_duplicate_key(tmp_path):
    text = '[[segments]]\nname = "trunk"\nname = "again"\njoint = "free"\n'
    expect_error(write(tmp_path, text), None, "line 3")


def test_not_utf8(tmp_path):
    path = tmp_path / SPEC_FILE
    path.write_bytes(b'[model]\nname = "\xff\xfe"\n')
    expect_error(path, None)


def test_missing_file(tmp_path):
    expect_error(tmp_path / "no_such_model.toml", None, "no such")
    expect_error(str(tmp_path / "no_such_model.toml"), None, "no such")


def test_unknown_builtin_name():
    expect_error("arm8", None, "built-in", name="arm8")


def test_directory_is_not_a_model(tmp_path):
    d = tmp_path / "model.toml"
    d.mkdir()
    expect_error(d, None)


@pytest.mark.parametrize("filename", ["arm.v2.toml", "my arm.toml"])
def test_default_name_from_any_file_name(tmp_path, filename):
    """Without [model] name the name comes from the file name, made valid; a name the user did not write is
    never an error."""
    body = load_spec(write(tmp_path, render(model=None), name=filename)).body
    assert body.nsegments == 4
    assert body.name and "." not in body.name and " " not in body.name


def test_default_name_from_dict():
    model = load_model({"segments": [{"name": "a", "joint": "fixed"}]})
    assert model.body.name and "<" not in model.body.name


# ------------------------------------------------------------------------------------------ valid specs
def test_minimal_valid_spec(tmp_path):
    spec = load_spec(write(tmp_path, render()))
    b = spec.body
    assert b.name == "t"
    assert b.coord_names == (
        "trunk.tx", "trunk.ty", "trunk.tz", "trunk.rx", "trunk.ry", "trunk.rz",
        "upperarm.rx", "upperarm.ry", "upperarm.rz", "forearm.flex", "forearm.pron", "hand.ry", "hand.rz",
    )
    np.testing.assert_array_equal(b.segments[1].offset_std, [0.03] * 3)  # scalar broadcast
    np.testing.assert_array_equal(b.segments[0].offset_std, [0.0] * 3)  # default: known
    np.testing.assert_array_equal(b.gravity, [0.0, 0.0, -9.81])
    assert b.magnetic_field is None
    assert spec.sensors == () and spec.estimation == {}
    assert all(s.range is None for s in b.segments)


def test_load_spec_accepts_str_and_path(tmp_path):
    path = write(tmp_path, render())
    assert load_spec(str(path)).body.ncoords == load_spec(path).body.ncoords == 13


def test_repeated_axis_euler_with_coords(tmp_path):
    segs = _apply(BASE_SEGMENTS, {2: {"sequence": '"zxz"', "coords": '["a", "b", "c"]'}})
    b = load_spec(write(tmp_path, render(segs))).body
    assert b.segments[2].joint.coords == ("a", "b", "c")
    assert b.segments[2].joint.sequence == "zxz"


def test_hinge_axis_default_and_normalised(tmp_path):
    segs = _apply(BASE_SEGMENTS, {3: {"joint": '"hinge"', "axis": "[0.0, 0.0, 2.0]", "initial": "0.3",
                                      "range": "[[-1.0, 1.0]]"}})
    b = load_spec(write(tmp_path, render(segs))).body
    assert b.segments[3].joint.axis == (0.0, 0.0, 1.0)
    np.testing.assert_array_equal(b.segments[3].initial, [0.3])
    np.testing.assert_array_equal(b.segments[3].range, [[-1.0, 1.0]])
    segs = _apply(BASE_SEGMENTS, {3: {"joint": '"hinge"'}})
    assert load_spec(write(tmp_path, render(segs))).body.segments[3].joint.axis == (0.0, 1.0, 0.0)


def test_range_and_initial_read(tmp_path):
    segs = _apply(BASE_SEGMENTS, {1: {"range": "[[-1.0, 0.5], [-1.5, 0.5], [-0.5, 1.0]]",
                                      "initial": "[0.1, -0.2, 0.3]", "initial_std": "[0.5, 0.4, 0.3]"}})
    seg = load_spec(write(tmp_path, render(segs))).body.segments[1]
    np.testing.assert_array_equal(seg.range, [[-1.0, 0.5], [-1.5, 0.5], [-0.5, 1.0]])
    np.testing.assert_array_equal(seg.initial, [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(seg.initial_std, [0.5, 0.4, 0.3])


# ----------------------------------------------------------------------------------------- sensor errors
SENSOR_CASES = [
    ("unknown_type", {0: {"type": '"pos"'}}, "sensors[0] ('hand_pose').type", "pos"),
    ("missing_type", {0: {"type": None}}, "sensors[0] ('hand_pose').type", None),
    ("duplicate_name", {1: {"name": '"hand_pose"'}}, "sensors[1] ('hand_pose').name", "duplicate"),
    ("dotted_name", {1: {"name": '"m.1"'}}, "sensors[1] ('m.1').name", None),
    ("missing_name", {1: {"name": None}}, "sensors[1].name", None),
    ("marker_unknown_segment", {1: {"segment": '"uperarm"'}}, "sensors[1] ('m1').segment", "uperarm"),
    ("marker_missing_segment", {1: {"segment": None}}, "sensors[1] ('m1').segment", None),
    ("marker_typo_field", {1: {"positon": "[0.0, 0.0, 0.0]"}}, "sensors[1] ('m1').positon", None),
    ("marker_missing_position", {1: {"position": None}}, "sensors[1] ('m1').position", None),
    ("marker_position_2_values", {1: {"position": "[0.0, 0.1]"}}, "sensors[1] ('m1').position", None),
    ("marker_position_nan", {1: {"position": "[0.0, nan, 0.1]"}}, "sensors[1] ('m1').position", None),
    ("marker_position_std_negative", {1: {"position_std": "-0.02"}}, "sensors[1] ('m1').position_std", None),
    ("marker_position_std_nan", {1: {"position_std": "nan"}}, "sensors[1] ('m1').position_std", None),
    ("marker_position_std_inf", {1: {"position_std": "[0.02, inf, 0.02]"}}, "sensors[1] ('m1').position_std",
     None),
    ("marker_position_std_2_values", {1: {"position_std": "[0.02, 0.02]"}}, "sensors[1] ('m1').position_std",
     None),
    ("marker_noise_zero", {1: {"noise": "0.0"}}, "sensors[1] ('m1').noise", None),
    ("marker_noise_negative", {1: {"noise": "-0.005"}}, "sensors[1] ('m1').noise", None),
    ("marker_noise_nan", {1: {"noise": "nan"}}, "sensors[1] ('m1').noise", None),
    ("marker_missing_noise", {1: {"noise": None}}, "sensors[1] ('m1').noise", None),
    ("marker_drift_negative", {1: {"drift": "-0.001"}}, "sensors[1] ('m1').drift", None),
    ("pose_noise_scalar", {0: {"noise": "0.002"}}, "sensors[0] ('hand_pose').noise", None),
    ("pose_noise_unknown_key", {0: {"noise": "{ pos = 0.002, rotation = 0.01 }"}},
     "sensors[0] ('hand_pose').noise.pos", None),
    ("pose_noise_rotation_negative", {0: {"noise": "{ position = 0.002, rotation = -0.01 }"}},
     "sensors[0] ('hand_pose').noise.rotation", None),
    ("pose_rotation_2_values", {0: {"rotation": "[0.0, 0.0]"}}, "sensors[0] ('hand_pose').rotation", None),
    ("pose_rotation_std_inf", {0: {"rotation_std": "inf"}}, "sensors[0] ('hand_pose').rotation_std", None),
    ("goniometer_unknown_coord", {2: {"coord": '"flx"'}}, "sensors[2] ('elbow_gonio').coord", "flx"),
    ("goniometer_missing_coord", {2: {"coord": None}}, "sensors[2] ('elbow_gonio').coord", None),
    ("goniometer_coord_of_other_joint", {2: {"coord": '"rx"'}}, "sensors[2] ('elbow_gonio').coord", None),
    ("goniometer_unknown_joint", {2: {"joint": '"elbow"'}}, "sensors[2] ('elbow_gonio').joint", "elbow"),
    ("goniometer_missing_joint", {2: {"joint": None}}, "sensors[2] ('elbow_gonio').joint", None),
    ("goniometer_gain_std_negative", {2: {"gain_std": "-0.05"}}, "sensors[2] ('elbow_gonio').gain_std", None),
    ("goniometer_bias_nan", {2: {"bias": "nan"}}, "sensors[2] ('elbow_gonio').bias", None),
    ("goniometer_typo_field", {2: {"gian": "1.0"}}, "sensors[2] ('elbow_gonio').gian", None),
]


@pytest.mark.parametrize("changes, field, fragment", [c[1:] for c in SENSOR_CASES],
                         ids=[c[0] for c in SENSOR_CASES])
def test_sensor_error(tmp_path, changes, field, fragment):
    path = write(tmp_path, render(sensors=_apply(BASE_SENSORS, changes)))
    expect_error(path, field, *([fragment] if fragment else []), loader=load_model)


def test_valid_sensors_load(tmp_path):
    model = load_model(write(tmp_path, render(sensors=BASE_SENSORS)))
    assert model.body.ncoords == 13
    assert tuple(s.name for s in model.sensors) == ("hand_pose", "m1", "elbow_gonio")


def test_load_model_rejects_segment_errors_too(tmp_path):
    path = write(tmp_path, render(_apply(BASE_SEGMENTS, {2: {"parent": '"uperarm"'}}), sensors=BASE_SENSORS))
    expect_error(path, f"{FA}.parent", loader=load_model)


# ---------------------------------------------------------------------------------------------- built-ins
PLUG_IN_GAIT = (
    "LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAK LSHO RSHO LUPA RUPA LELB RELB LFRM RFRM LWRA RWRA LWRB RWRB "
    "LFIN RFIN LASI RASI LPSI RPSI LTHI RTHI LKNE RKNE LTIB RTIB LANK RANK LHEE RHEE LTOE RTOE"
).split()
ASYMMETRIC_MARKERS = {"UPA", "FRM", "THI", "TIB"}  # placed at different heights left and right on purpose
MIRROR_FLIPS = {"rx": True, "ry": False, "rz": True, "flex": False, "pron": True, "angle": False}


def _q(body, **values) -> np.ndarray:
    """Coordinates: zero except ``values`` (keys ``segment__coord``)."""
    q = np.zeros(body.ncoords)
    for key, v in values.items():
        q[body.coord_index(key.replace("__", "."))] = v
    return q


def _origin(body, q, seg) -> np.ndarray:
    return forward(body, q).p[body.segment_index(seg)]


def _sensor_world(spec, q) -> dict[str, np.ndarray]:
    kin = forward(spec.body, q)
    return {t["name"]: point(kin, spec.body.segment_index(t["segment"]), np.asarray(t["position"], float))[0]
            for t in spec.sensors}


def _mirror(v) -> np.ndarray:
    return np.asarray(v, float) * [1.0, -1.0, 1.0]


@pytest.mark.parametrize("name", BUILTIN_MODELS)
def test_builtin_loads(name):
    spec = load_spec(name)
    assert spec.body.name == name
    desc = spec.raw["model"]["description"]
    assert isinstance(desc, str) and desc.strip()
    model = load_model(name)
    assert len(model.sensors) == len(spec.sensors)
    assert len({s.name for s in model.sensors}) == len(model.sensors)


@pytest.mark.parametrize("name", BUILTIN_MODELS)
def test_builtin_ranges_and_priors(name):
    for seg in load_spec(name).body.segments:
        n = seg.joint.ncoords
        if n == 0:
            continue
        assert seg.range is not None and seg.range.shape == (n, 2), seg.name
        assert np.all(seg.range[:, 0] < seg.range[:, 1])
        assert np.all(np.isfinite(seg.range))
        assert np.all((seg.initial >= seg.range[:, 0]) & (seg.initial <= seg.range[:, 1])), seg.name
        assert np.all(seg.initial_std > 0), seg.name
        rot = ~np.asarray(seg.joint.translational)
        assert np.all(np.abs(seg.range[rot]) <= np.pi), seg.name


@pytest.mark.parametrize("name", BUILTIN_MODELS)
def test_builtin_segment_frames(name):
    """At zero coordinates every segment frame is parallel to the world, except the hands, whose frames are
    turned so that their axis2 wrist rotates about axes across the hand: x distal (down), y left, z forward."""
    body = load_spec(name).body
    R = forward(body, np.zeros(body.ncoords)).R
    for k, seg in enumerate(body.segments):
        if seg.name.startswith("hand"):
            np.testing.assert_allclose(R[k], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12, err_msg=seg.name)
        else:
            np.testing.assert_allclose(R[k], np.eye(3), atol=1e-12, err_msg=seg.name)


def test_arm7_structure():
    spec = load_spec("arm7")
    b = spec.body
    assert b.ncoords == 13
    assert b.segment_names == ("trunk", "upperarm", "forearm", "hand")
    assert [s.joint.type for s in b.segments] == ["free", "ball", "euler", "axis2"]
    assert b.coord_names[6:] == ("upperarm.rx", "upperarm.ry", "upperarm.rz", "forearm.flex", "forearm.pron",
                                 "hand.ry", "hand.rz")
    assert b.segments[2].joint.sequence == "yz"  # flexion about y, then pronation about the long axis z
    np.testing.assert_array_equal(b.segments[0].offset_std, 0.0)
    for seg in b.segments[1:]:
        np.testing.assert_array_equal(seg.offset_std, 0.03)
    assert [t["name"] for t in spec.sensors] == ["trunk_pose", "upperarm_pose", "forearm_pose", "hand_pose"]
    # placement priors: about 3 cm and 3 degrees, except what no movement can reveal (arm7.toml's comments): the
    # trunk sensor defines the trunk frame (known exactly), the upper-arm sensor's turn about the elbow's
    # flexion axis (y) and the forearm sensor's roll about its long axis (z) are known to 0.005 rad
    position_std = {"trunk_pose": 0.0, "upperarm_pose": 0.03, "forearm_pose": 0.03, "hand_pose": 0.03}
    rotation_std = {"trunk_pose": 0.0, "upperarm_pose": [0.05, 0.005, 0.05], "forearm_pose": [0.05, 0.05, 0.005],
                    "hand_pose": 0.05}
    for t, seg in zip(spec.sensors, b.segment_names):
        assert t["type"] == "pose" and t["segment"] == seg
        assert t["position_std"] == position_std[t["name"]] and t["rotation_std"] == rotation_std[t["name"]]
        assert t["noise"] == {"position": 0.002, "rotation": 0.01}


def test_arm7_geometry():
    spec = load_spec("arm7")
    b = spec.body
    q0 = np.zeros(b.ncoords)
    sh, el, wr = (_origin(b, q0, s) for s in ("upperarm", "forearm", "hand"))
    assert 1.30 < sh[2] < 1.50 and sh[1] < -0.12  # a right shoulder of a standing adult
    assert 0.25 < np.linalg.norm(sh - el) < 0.35 and 0.22 < np.linalg.norm(el - wr) < 0.32
    np.testing.assert_allclose((sh - el)[:2], 0.0, atol=1e-12)  # arm hanging straight down
    # every sensor is on the skin of its segment, near the bone
    for t, x in _sensor_world(spec, q0).items():
        assert 0.02 < abs(x[1] - sh[1]) < 0.08 or t == "trunk_pose", t
    # elbow flexion (negative about +y) brings the hand forward; pronation turns the palm (+y) backwards
    assert _origin(b, _q(b, forearm__flex=-1.0), "hand")[0] > wr[0] + 0.2
    palm = np.array([0.0, 0.05, -0.27])  # palm side of the right forearm at the wrist (thumb forward)
    palm_pronated = point(forward(b, _q(b, forearm__pron=0.5)), b.segment_index("forearm"), palm)[0]
    assert palm_pronated[0] < wr[0] - 0.02
    # wrist flexion (hand rz > 0) takes the right hand towards the palm (+y)
    tip = point(forward(b, _q(b, hand__rz=0.5)), b.segment_index("hand"), np.array([0.1, 0.0, 0.0]))[0]
    assert tip[1] > wr[1] + 0.04
    lo, hi = b.segments[2].range[0]
    assert hi <= 0.0 and lo <= -1.5


def test_fullbody_structure():
    spec = load_spec("fullbody")
    b = spec.body
    assert 36 <= b.ncoords <= 44
    segs = {s.name: s for s in b.segments}
    expect = {"pelvis": "free", "torso": "ball", "head": "ball"}
    for side in "rl":
        expect |= {f"upperarm_{side}": "ball", f"forearm_{side}": "euler", f"hand_{side}": "axis2",
                   f"thigh_{side}": "ball", f"shank_{side}": "hinge", f"foot_{side}": "axis2"}
    assert {k: s.joint.type for k, s in segs.items()} == expect
    for side in "rl":
        assert segs[f"forearm_{side}"].joint.ncoords == 2
        assert segs[f"shank_{side}"].joint.axis == (0.0, 1.0, 0.0)
    np.testing.assert_array_equal(segs["pelvis"].offset, [0.0, 0.0, 0.95])
    np.testing.assert_array_equal(segs["pelvis"].offset_std, 0.0)
    # joint centres known to 2 cm, except the wrist centres (between the styloid markers): 5 mm
    for s in b.segments[1:]:
        np.testing.assert_array_equal(s.offset_std, 0.005 if s.name.startswith("hand_") else 0.02, err_msg=s.name)
    names = [t["name"] for t in spec.sensors]
    assert 36 <= len(names) <= 44 and len(set(names)) == len(names)
    assert set(PLUG_IN_GAIT) <= set(names)
    # markers on palpated landmarks known to 5 mm; wand and plate markers (fullbody.toml's comments) to 2 cm
    wands = {f"{side}{m}" for side in "LR" for m in ("UPA", "FRM", "THI", "TIB")} | {"RBAK"}
    for t in spec.sensors:
        std = 0.02 if t["name"] in wands else 0.005
        assert t["type"] == "marker" and t["position_std"] == std and t["noise"] == 0.005, t["name"]


def test_fullbody_geometry():
    """A 1.75 m adult standing at the initial coordinates: heights, feet on the floor, hands at hip height."""
    spec = load_spec("fullbody")
    b = spec.body
    q = b.initial
    m = _sensor_world(spec, q)
    o = {s: _origin(b, q, s) for s in b.segment_names}
    head = [m[k][2] for k in ("LFHD", "RFHD", "LBHD", "RBHD")]
    assert 1.60 < min(head) and max(head) < 1.75
    assert 1.30 < o["upperarm_r"][2] < 1.50
    assert 0.85 < o["thigh_r"][2] < 1.00
    assert 0.45 < o["shank_r"][2] < 0.55
    for k in ("LHEE", "RHEE", "LTOE", "RTOE", "LANK", "RANK"):
        assert 0.0 < m[k][2] < 0.10, k
    for side in "rl":
        assert abs(o[f"hand_{side}"][2] - o[f"thigh_{side}"][2]) < 0.15  # wrists at hip height
        assert 0.20 < m[f"{side.upper()}TOE"][0] - m[f"{side.upper()}HEE"][0] < 0.30  # foot length
    # markers on the skin of their segment, near it
    for t in spec.sensors:
        assert np.linalg.norm(t["position"]) < 0.5, t["name"]
    assert m["CLAV"][0] > m["C7"][0] + 0.1 and m["STRN"][0] > m["T10"][0] + 0.15  # chest in front of the back
    assert m["LASI"][0] > m["LPSI"][0] + 0.12


def test_fullbody_left_right_symmetric():
    spec = load_spec("fullbody")
    b = spec.body
    q0 = np.zeros(b.ncoords)
    kin = forward(b, q0)
    for k, seg in enumerate(b.segments):
        if not seg.name.endswith("_l"):
            continue
        r = b.segment_index(seg.name[:-2] + "_r")
        np.testing.assert_allclose(kin.p[k], _mirror(kin.p[r]), atol=1e-12, err_msg=seg.name)
        assert seg.joint.coords == b.segments[r].joint.coords
        flips = np.array([MIRROR_FLIPS[c] for c in seg.joint.coords])
        rr = b.segments[r].range
        mirrored = np.where(flips[:, None], -rr[:, ::-1], rr)
        np.testing.assert_allclose(seg.range, mirrored, err_msg=f"{seg.name}: range is not the mirror image")
        np.testing.assert_allclose(seg.initial, np.where(flips, -1, 1) * b.segments[r].initial)
    m = _sensor_world(spec, q0)
    for name, x in m.items():
        if name[0] != "L" or "R" + name[1:] not in m:
            continue
        tol = 0.06 if name[1:] in ASYMMETRIC_MARKERS else 1e-12
        np.testing.assert_allclose(x, _mirror(m["R" + name[1:]]), atol=tol, err_msg=name)
    for name in ("C7", "T10", "CLAV", "STRN"):
        assert abs(m[name][1]) < 1e-12


def test_fullbody_joint_signs():
    """The signs the model file's comments state."""
    b = load_spec("fullbody").body
    q0 = np.zeros(b.ncoords)
    for s in "rl":
        ankle0, knee0, wrist0 = _origin(b, q0, f"foot_{s}"), _origin(b, q0, f"shank_{s}"), _origin(b, q0, f"hand_{s}")
        # knee flexion (positive about +y) takes the shank backwards
        assert _origin(b, _q(b, **{f"shank_{s}__angle": 0.5}), f"foot_{s}")[0] < ankle0[0] - 0.15
        # hip flexion (negative ry) takes the thigh forwards
        assert _origin(b, _q(b, **{f"thigh_{s}__ry": -0.5}), f"shank_{s}")[0] > knee0[0] + 0.15
        # elbow flexion (negative flex) takes the forearm forwards
        assert _origin(b, _q(b, **{f"forearm_{s}__flex": -1.0}), f"hand_{s}")[0] > wrist0[0] + 0.2
        lo, hi = b.segments[b.segment_index(f"shank_{s}")].range[0]
        assert lo >= 0.0 and hi >= 1.0
    # abduction takes each arm away from the midline
    right = _origin(b, _q(b, upperarm_r__rx=-0.5), "forearm_r")
    left = _origin(b, _q(b, upperarm_l__rx=0.5), "forearm_l")
    assert right[1] < -0.25 and left[1] > 0.25


# -------------------------------------------------------------------------------------------- command line
def _bad_inputs(tmp_path: Path) -> dict[str, Path]:
    return {
        "unknown_parent": write(tmp_path, render(_apply(BASE_SEGMENTS, {2: {"parent": '"uperarm"'}})),
                                "bad_parent.toml"),
        "invalid_toml": write(tmp_path, '[[segments]]\nname = "trunk"\njoint "free"\n', "bad_syntax.toml"),
        "unknown_sensor_type": write(tmp_path, render(sensors=_apply(BASE_SENSORS, {0: {"type": '"pos"'}})),
                                     "bad_sensor.toml"),
        "missing_file": tmp_path / "missing_model.toml",
    }


@pytest.mark.parametrize("case", ["unknown_parent", "invalid_toml", "unknown_sensor_type", "missing_file"])
def test_cli_simulate_bad_spec(tmp_path, case):
    bad = _bad_inputs(tmp_path)[case]
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.run(
        [sys.executable, "-m", "kinefuse", "simulate", str(bad), "--duration", "1", "--rate", "10", "--seed", "1",
         "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=120, env=env,
    )
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {proc.stderr!r}"
    assert bad.name in lines[0], lines[0]
