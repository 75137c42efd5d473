"""OpenSim marker set files added to an ``.osim`` model (``kinefuse.io.osim.read_marker_set``, ``load_model(...,
marker_set=)``, ``kinefuse estimate --marker-set``) and written into the estimated model (``io.osim_write``).

* The shared ``gait2354_Scale_MarkerSet.xml`` (OpenSim 3 layout, ``<body>``) on ``gait2354_simbody.osim`` (no
  markers of its own): its 39 markers, their names, bodies and locations as an ElementTree parse of the file has
  them, in file order.
* ``Model.updateMarkerSet`` semantics on arm26 (which has markers): a same-name marker replaced in place (new body,
  new location), the others appended in file order; the ways a marker names its body (``<body>``,
  ``<socket_parent_frame>`` as ``/bodyset/NAME``, ``NAME`` or ``/ground``); the one-line errors.
* The oracle (OpenSim 4.6): kinefuse's marker predictions for gait2354 + the marker set, and for the arm26 merge,
  equal OpenSim's ``getLocationInGround`` after ``model.updateMarkerSet(opensim.MarkerSet(path))`` at random
  coordinate values, to 1e-10 m.
* The command line and the API: ``--marker-set`` estimates and writes ``<model>_kinefuse.osim`` (the same as the
  API's); a marker set with a built-in model is refused (exit 2, one line).
* The written model: all 39 markers, appended to the file's empty ``<objects />`` one per line; everything else
  byte for byte but the estimated ``<translation>`` lines, the name and the comment; OpenSim loads it and its
  markers equal kinefuse's with the estimates of the last frame (1e-9 m); read again, its priors are the
  estimates. On arm26 (moved, replaced, appended markers; no ``<MarkerSet>`` at all; an empty ``<objects />``)
  and a small OpenSim 3.x model, with a stand-in Result: with nothing moved the written file in OpenSim equals the
  original after ``updateMarkerSet``; with random estimates it equals kinefuse's predictions.

The estimation runs on the first 40 frames of ``subject01_walk1.trc`` to keep the file quick. Real data come
from ``shared/data`` (skipped when absent); OpenSim only where used (skipped without its bindings).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from osim_xml import data as _data, opensim_module as _opensim, estimated_geometry
from osim_xml import MODELS, trc_subset
from osim_xml import vec as _v
from osim_xml import vec3 as _vec3

import kinefuse
from kinefuse.api import load_model
from kinefuse.io.markers import label_to_name
from kinefuse.io.osim import coordinate_values, read_marker_set, read_osim
from kinefuse.io.osim_model import kept_bodies
from kinefuse.io.osim_write import NAME_SUFFIX, write_estimated_osim
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError

GAIT = MODELS["gait2354"]
MARKER_SET = "gait2354_walk/gait2354_Scale_MarkerSet.xml"
WALK = "gait2354_walk/subject01_walk1.trc"
ARM26 = MODELS["arm26"]
SHORT_FRAMES = 40

_ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _one_line_error(excinfo, path: Path, *fragments: str) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{path}: "), msg
    for frag in fragments:
        assert frag in msg, (frag, msg)
    return msg


def parse_marker_set(path: Path) -> list[tuple[str, str, np.ndarray]]:
    """(name, body, location) of each ``<Marker>`` of a marker set file, by ElementTree (independent of kinefuse):
    the body from ``<body>`` or ``<socket_parent_frame>`` (its last path element)."""
    root = ET.parse(path).getroot()
    mset = root if root.tag == "MarkerSet" else root.find("MarkerSet")
    out = []
    for mk in mset.find("objects"):
        if mk.tag != "Marker":
            continue
        ref = (mk.findtext("body") or mk.findtext("socket_parent_frame")).strip()
        loc = np.array([float(t) for t in mk.findtext("location").split()])
        out.append((mk.get("name"), ref.rstrip("/").split("/")[-1], loc))
    return out


def _marker_set_xml(markers: list[tuple[str, str, str, object]], version: int = 40000) -> str:
    """A marker set file: ``(name, tag, frame reference, location)`` per marker (``tag`` ``body`` or
    ``socket_parent_frame``; a location given as text is written as it is)."""
    objs = "".join(f'\n\t\t\t<Marker name="{n}">\n\t\t\t\t<{tag}>{ref}</{tag}>\n\t\t\t\t<location>'
                   f"{loc if isinstance(loc, str) else _v(loc)}</location>\n\t\t\t\t<fixed>false</fixed>\n\t\t\t</Marker>"
                   for n, tag, ref, loc in markers)
    return (f'<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="{version}">\n\t<MarkerSet name="ms">'
            f"\n\t\t<objects>{objs}\n\t\t</objects>\n\t\t<groups />\n\t</MarkerSet>\n</OpenSimDocument>\n")


# ----------------------------------------------------------------------------------------------------------
# poses, kinefuse's and OpenSim's markers
# ----------------------------------------------------------------------------------------------------------


def random_values(osim, rng) -> dict[str, np.ndarray]:
    """Every coordinate's value: the unlocked, independent ones uniform in their range."""
    dependent = set(osim.dependent_coordinates())
    q = {c.name: rng.uniform(*c.range) for c in osim.coordinates if not c.locked and c.name not in dependent}
    return coordinate_values(osim, q)


def opensim_markers(m, state, osim, values) -> dict[str, np.ndarray]:
    """OpenSim's markers in ground at ``values`` (``m`` an initialised opensim.Model of the same coordinates)."""
    cs, ms = m.getCoordinateSet(), m.getMarkerSet()
    for c in osim.coordinates:
        if not c.locked:
            cs.get(c.name).setValue(state, float(values[c.name]), False)
    m.realizePosition(state)
    return {ms.get(i).getName(): _vec3(ms.get(i).getLocationInGround(state)) for i in range(ms.getSize())}


def kinefuse_markers(model, values, offsets=None, params=None) -> dict[str, np.ndarray]:
    """kinefuse's marker predictions (sensor name -> position) at the OpenSim coordinate values ``values``
    (kinefuse's coordinates are ``<segment>.<opensim name>``)."""
    body = model.body
    q = np.array([float(values[n.split(".", 1)[1]]) for n in body.coord_names])
    kin = forward(body, q) if offsets is None else forward(body, q, offsets=offsets)
    return {s.name: s.predict(body, kin, s.mean if params is None else params[s.name]) for s in model.sensors}


def written_vs_estimate(result, written: Path, frame: int = -1, poses: int = 3) -> float:
    """Max |OpenSim marker of the written file - kinefuse's prediction with the estimates at ``frame``| over
    ``poses`` random poses; every sensor of the model compared."""
    opensim = _opensim()
    offsets, params = estimated_geometry(result, frame)
    osim = read_osim(written)
    m = opensim.Model(str(written))
    state = m.initSystem()
    kept = set(kept_bodies(osim))
    compared = [mk.name for mk in osim.markers if mk.body in kept]
    assert sorted(label_to_name(n) for n in compared) == sorted(s.name for s in result.model.sensors)
    rng = np.random.default_rng(zlib.crc32(written.name.encode()))
    worst = 0.0
    for _ in range(poses):
        values = random_values(osim, rng)
        got = opensim_markers(m, state, osim, values)
        mine = kinefuse_markers(result.model, values, offsets, params)
        worst = max(worst, max(float(np.abs(mine[label_to_name(n)] - got[n]).max()) for n in compared))
    return worst


def reread_error(result, written: Path, frame: int = -1) -> float:
    """Max |prior of the written file read again (without the marker set) - estimate|."""
    offsets, params = estimated_geometry(result, frame)
    again = load_model(written)
    assert again.body.segment_names == result.model.body.segment_names
    assert [s.name for s in again.sensors] == [s.name for s in result.model.sensors]
    err = float(np.abs(again.body.offsets - offsets).max())
    return max([err] + [float(np.abs(s.mean - params[s.name]).max()) for s in again.sensors])


def fake_result(model, scale: float, seed: int = 0, frames: int = 3):
    """What ``write_estimated_osim`` reads of a Result: every non-root offset and every marker position
    "estimated" at the prior plus N(0, ``scale``) (``scale`` 0: exactly the prior)."""
    rng = np.random.default_rng(seed)
    values = {}
    for i, seg in enumerate(model.body.segments):
        if seg.parent >= 0:
            for c, ax in enumerate("xyz"):
                values[f"{seg.name}.offset.{ax}"] = model.body.offsets[i, c] + rng.normal(0, scale, frames)
    for s in model.sensors:
        for c, pn in enumerate(s.qualified_param_names()):
            values[pn] = s.mean[c] + rng.normal(0, scale, frames)
    params = SimpleNamespace(names=tuple(values))
    return SimpleNamespace(model=model, output=SimpleNamespace(layout=SimpleNamespace(params=params)),
                           time=np.arange(frames) * 0.01, value=values.__getitem__)


# ----------------------------------------------------------------------------------------------------------
# reading: the shared marker set, merge semantics, the frame references
# ----------------------------------------------------------------------------------------------------------


def test_shared_marker_set_on_the_generic_gait2354():
    path, ms = _data(GAIT), _data(MARKER_SET)
    osim = read_osim(path)
    assert osim.markers == ()
    merged = read_marker_set(ms, osim)
    expected = parse_marker_set(ms)
    assert len(expected) == 39 == len(merged.markers)
    assert merged.marker_names == tuple(n for n, _, _ in expected)
    for mk, (name, body, loc) in zip(merged.markers, expected):
        assert mk.body == body, name
        np.testing.assert_array_equal(mk.location, loc, err_msg=name)
        assert mk.fixed is False
        assert merged.marker(name) is mk
    assert osim.markers == ()  # the model read is not changed
    # everything else as read_osim gave it
    assert (merged.name, merged.bodies, merged.joints, merged.coordinates) == (
        osim.name, osim.bodies, osim.joints, osim.coordinates)
    model = load_model(path, ms)
    assert model.marker_set == str(ms) and load_model(path).marker_set is None
    assert [s.name for s in model.sensors] == [label_to_name(n) for n, _, _ in expected]
    seg = {s.name: model.body.segment_names[s.segment] for s in model.sensors}
    assert all(seg[label_to_name(n)] == b for n, b, _ in expected)  # every body with a marker is a segment


def _arm26_update() -> list[tuple[str, str, str, object]]:
    return [
        ("r_humerus_epicondyle", "socket_parent_frame", "/bodyset/r_ulna_radius_hand", [0.01, -0.1, 0.02]),  # moved
        ("new_on_humerus", "socket_parent_frame", "/bodyset/r_humerus", [0.03, -0.15, 0.04]),  # appended
        ("r_acromion", "socket_parent_frame", "/bodyset/base", [-0.02, 0.05, 0.16]),  # same body, new location
        ("lab_origin", "socket_parent_frame", "/ground", [0.5, 0.0, 0.25]),  # appended, on ground
    ]


def test_same_name_replaced_in_place_others_appended_in_file_order(tmp_path):
    path = _data(ARM26)
    ms = tmp_path / "arm26_update.xml"
    ms.write_text(_marker_set_xml(_arm26_update()))
    osim = read_osim(path)
    assert osim.marker_names == ("r_acromion", "r_humerus_epicondyle", "r_radius_styloid")
    merged = read_marker_set(ms, osim)
    assert merged.marker_names == ("r_acromion", "r_humerus_epicondyle", "r_radius_styloid", "new_on_humerus",
                                   "lab_origin")
    want = {"r_acromion": ("base", [-0.02, 0.05, 0.16]),
            "r_humerus_epicondyle": ("r_ulna_radius_hand", [0.01, -0.1, 0.02]),
            "r_radius_styloid": (osim.marker("r_radius_styloid").body, osim.marker("r_radius_styloid").location),
            "new_on_humerus": ("r_humerus", [0.03, -0.15, 0.04]),
            "lab_origin": ("ground", [0.5, 0.0, 0.25])}
    for name, (body, loc) in want.items():
        assert merged.marker(name).body == body, name
        np.testing.assert_array_equal(merged.marker(name).location, loc, err_msg=name)
    assert merged.marker("r_radius_styloid") is osim.marker("r_radius_styloid")
    assert osim.marker("r_humerus_epicondyle").body == "r_humerus"  # the model read is not changed
    # as a kinefuse model: the ground marker is no sensor; the moved one sits on its new segment
    model = load_model(path, ms)
    assert [s.name for s in model.sensors] == ["r_acromion", "r_humerus_epicondyle", "r_radius_styloid",
                                               "new_on_humerus"]
    assert model.body.segment_names[model.sensor("r_humerus_epicondyle").segment] == "r_ulna_radius_hand"
    # a second marker set on top of the merged model replaces again (no duplicates)
    again = read_marker_set(ms, merged)
    assert again.marker_names == merged.marker_names


def test_arm26_merge_matches_opensim_update_marker_set(tmp_path):
    """Same bodies, locations and ground positions as OpenSim's updateMarkerSet, name by name (OpenSim 4.6 puts a
    replaced marker at the end of its set; kinefuse keeps it in its place: only the order differs)."""
    opensim = _opensim()
    path = _data(ARM26)
    ms = tmp_path / "arm26_update.xml"
    ms.write_text(_marker_set_xml(_arm26_update()))
    osim = read_marker_set(ms, read_osim(path))
    model = load_model(path, ms)
    m = opensim.Model(str(path))
    m.updateMarkerSet(opensim.MarkerSet(str(ms)))
    state = m.initSystem()
    oms = m.getMarkerSet()
    assert sorted(oms.get(i).getName() for i in range(oms.getSize())) == sorted(osim.marker_names)
    for mk in osim.markers:
        o = oms.get(mk.name)
        assert o.getParentFrameName() == ("/ground" if mk.body == "ground" else f"/bodyset/{mk.body}")
        np.testing.assert_array_equal(_vec3(o.get_location()), mk.location)
    rng = np.random.default_rng(7)
    for _ in range(5):
        values = random_values(osim, rng)
        got = opensim_markers(m, state, osim, values)
        mine = kinefuse_markers(model, values)
        assert set(mine) == set(got) - {"lab_origin"}
        for name, x in mine.items():
            assert np.abs(x - got[name]).max() < 1e-10, name
        np.testing.assert_allclose(got["lab_origin"], [0.5, 0.0, 0.25], atol=1e-15)


@pytest.mark.parametrize("tag, ref", [
    ("socket_parent_frame", "/bodyset/r_humerus"),
    ("socket_parent_frame", "r_humerus"),
    ("socket_parent_frame", "../bodyset/r_humerus"),
    ("socket_parent_frame_connectee_name", "r_humerus"),
    ("body", " r_humerus "),
])
def test_frame_references_accepted(tag, ref, tmp_path):
    osim = read_osim(_data(ARM26))
    ms = tmp_path / "ms.xml"
    ms.write_text(_marker_set_xml([("mk", tag, ref, [0.1, 0.2, 0.3])]))
    mk = read_marker_set(ms, osim).marker("mk")
    assert mk.body == "r_humerus"
    np.testing.assert_array_equal(mk.location, [0.1, 0.2, 0.3])


def test_ground_a_bare_marker_set_root_and_defaults(tmp_path):
    osim = read_osim(_data(ARM26))
    ms = tmp_path / "ms.xml"
    ms.write_text('<MarkerSet><objects><Marker name="g"><socket_parent_frame>/ground</socket_parent_frame>'
                  '</Marker><Marker name="h"><body>ground</body><location>1 2 3</location><fixed>true</fixed>'
                  "</Marker></objects></MarkerSet>")
    merged = read_marker_set(ms, osim)
    assert merged.marker_names[-2:] == ("g", "h")
    g, h = merged.marker("g"), merged.marker("h")
    assert (g.body, h.body) == ("ground", "ground")
    np.testing.assert_array_equal(g.location, [0, 0, 0])  # OpenSim's default location
    assert g.fixed is False and h.fixed is True


# ----------------------------------------------------------------------------------------------------------
# errors: one line, naming the file (and the marker)
# ----------------------------------------------------------------------------------------------------------


def _doc(objects: str) -> str:
    return f'<?xml version="1.0"?>\n<OpenSimDocument Version="40000"><MarkerSet name="ms"><objects>{objects}' \
           "</objects></MarkerSet></OpenSimDocument>\n"


def _mk(name: str, ref: str, loc: str = "0 0 0", tag: str = "socket_parent_frame") -> str:
    return f'<Marker name="{name}"><{tag}>{ref}</{tag}><location>{loc}</location></Marker>'


ERRORS = {
    "unknown body": (_doc(_mk("mk_a", "/bodyset/no_such_body")), ["'mk_a'", "no_such_body", "not a body"]),
    "unknown body (3.x)": (_doc(_mk("mk_a", "femur_r", tag="body")), ["'mk_a'", "femur_r", "not a body"]),
    "offset frame": (_doc(_mk("mk_f", "/bodyset/r_humerus/some_frame")), ["'mk_f'", "/bodyset/r_humerus/some_frame"]),
    "joint frame": (_doc(_mk("mk_j", "/jointset/r_shoulder/r_shoulder_offset")), ["'mk_j'", "/jointset/r_shoulder"]),
    "duplicate": (_doc(_mk("twice", "/bodyset/base") + _mk("other", "/ground") + _mk("twice", "/bodyset/r_humerus")),
                  ["'twice'", "listed twice"]),
    "empty objects": (_doc(""), ["no <Marker>"]),
    "no objects": ('<OpenSimDocument Version="40000"><MarkerSet name="ms"/></OpenSimDocument>', ["no <Marker>"]),
    "only other elements": (_doc('<Probe name="x"/>'), ["no <Marker>"]),
    "a model file": (('<OpenSimDocument Version="40000"><Model name="m"><MarkerSet><objects>'
                      f'{_mk("a", "/ground")}</objects></MarkerSet></Model></OpenSimDocument>'),
                     ["not an OpenSim marker set file", "<OpenSimDocument>"]),
    "another root": ("<IKTaskSet><objects/></IKTaskSet>", ["not an OpenSim marker set file", "<IKTaskSet>"]),
    "location of 2": (_doc(_mk("loc2", "/bodyset/base", "1 2")), ["'loc2'", "<location> needs 3 numbers, got 2"]),
    "location of 4": (_doc(_mk("loc4", "/bodyset/base", "1 2 3 4")), ["'loc4'", "<location> needs 3 numbers"]),
    "location text": (_doc(_mk("loct", "/bodyset/base", "0.1 abc\n 0.2")), ["'loct'", "<location> is not a list"]),
    "location nan": (_doc(_mk("locn", "/bodyset/base", "0.1 nan 0.2")), ["'locn'", "non-finite"]),
    "no frame": (_doc('<Marker name="lost"><location>0 0 0</location></Marker>'), ["'lost'", "no <body>"]),
    "no name": (_doc("<Marker><body>base</body></Marker>"), ["without a name"]),
    "bad fixed": (_doc('<Marker name="fx"><body>base</body><fixed>maybe</fixed></Marker>'), ["'fx'", "<fixed>"]),
    "not XML": ("<OpenSimDocument><MarkerSet>", ["not valid XML"]),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_errors_are_one_line_naming_file_and_marker(case, tmp_path):
    osim = read_osim(_data(ARM26))
    text, fragments = ERRORS[case]
    ms = tmp_path / "bad_marker_set.xml"
    ms.write_text(text)
    with pytest.raises(SpecError) as e:
        read_marker_set(ms, osim)
    _one_line_error(e, ms, *fragments)


def test_missing_file_and_load_model_errors(tmp_path):
    path, ms = _data(GAIT), _data(MARKER_SET)
    missing = tmp_path / "nope.xml"
    with pytest.raises(SpecError) as e:
        load_model(path, missing)
    _one_line_error(e, missing, "no such file")
    # a marker set of another model's bodies (the generic gait2354's markers on arm26)
    with pytest.raises(SpecError) as e:
        load_model(_data(ARM26), ms)
    _one_line_error(e, ms, "'Sternum'", "torso", "not a body")
    for source in ("arm7", {"model": {"name": "x"}}):
        with pytest.raises(SpecError) as e:
            load_model(source, ms)
        msg = str(e.value)
        assert "\n" not in msg and "--marker-set" in msg and str(ms) in msg and ".osim" in msg
    assert "arm7" in str(pytest.raises(SpecError, load_model, "arm7", ms).value)
    loaded = load_model(path)
    with pytest.raises(SpecError, match="loaded Model"):
        kinefuse.estimate(loaded, _data(WALK), marker_set=ms)


# ----------------------------------------------------------------------------------------------------------
# the oracle: gait2354 + the marker set against OpenSim's updateMarkerSet
# ----------------------------------------------------------------------------------------------------------


def test_gait2354_markers_match_opensim_update_marker_set():
    opensim = _opensim()
    path, ms = _data(GAIT), _data(MARKER_SET)
    model = load_model(path, ms)
    osim = read_marker_set(ms, read_osim(path))
    m = opensim.Model(str(path))
    m.updateMarkerSet(opensim.MarkerSet(str(ms)))
    state = m.initSystem()
    assert m.getMarkerSet().getSize() == 39
    rng = np.random.default_rng(2354)
    worst = 0.0
    for _ in range(5):
        values = random_values(osim, rng)
        got = opensim_markers(m, state, osim, values)
        mine = kinefuse_markers(model, values)
        assert len(got) == len(mine) == 39
        assert sorted(mine) == sorted(label_to_name(n) for n in got)
        worst = max(worst, max(float(np.abs(mine[label_to_name(n)] - x).max()) for n, x in got.items()))
    assert worst < 1e-10, worst


# ----------------------------------------------------------------------------------------------------------
# estimating: the API and the command line
# ----------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_walk(tmp_path_factory) -> Path:
    """The first 40 frames of subject01_walk1.trc (its header, NumFrames set to 40)."""
    src = _data(WALK)
    lines = src.read_text().splitlines(keepends=True)
    assert lines[5].strip() == "" and lines[6].split("\t")[0] == "1"
    return trc_subset(src, tmp_path_factory.mktemp("marker_set") / "walk40.trc", SHORT_FRAMES)


@pytest.fixture(scope="module")
def walk_result(short_walk):
    return kinefuse.estimate(_data(GAIT), short_walk, marker_set=_data(MARKER_SET))


def test_api_estimates_with_the_marker_set(walk_result):
    res = walk_result
    assert len(res.time) == SHORT_FRAMES
    assert res.model.marker_set == str(_data(MARKER_SET)) and len(res.model.sensors) == 39
    names = res.output.layout.params.names
    assert any(".offset." in n for n in names) and sum(".position." in n for n in names) >= 3 * 30


def _kinefuse_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kinefuse", *map(str, args)], capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, env=_ENV, timeout=300, check=False)


def test_cli_marker_set_writes_the_model_the_api_writes(short_walk, walk_result, tmp_path):
    ms = _data(MARKER_SET)
    out = tmp_path / "cli"
    proc = _kinefuse_cli("estimate", _data(GAIT), short_walk, "--marker-set", ms, "--out", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    written = out / "gait2354_simbody_kinefuse.osim"
    for f in ("states.csv", "results.nc", "summary.json", "walk40_ik.mot"):
        assert (out / f).is_file(), f
    assert written.is_file()
    cli = read_osim(written)
    assert cli.marker_names == tuple(n for n, _, _ in parse_marker_set(ms))
    header = (out / "states.csv").read_text().split("\n", 1)[0].split(",")
    assert "R_ASIS.position.x" in header and "pelvis.pelvis_tilt" in header
    # the same estimates as the API's (same data, same arithmetic): the same written geometry
    api = read_osim(write_estimated_osim(walk_result, tmp_path / "api.osim"))
    assert [(m.name, m.body) for m in api.markers] == [(m.name, m.body) for m in cli.markers]
    err = max(float(np.abs(a.location - b.location).max()) for a, b in zip(api.markers, cli.markers))
    for ja, jb in zip(api.joints, cli.joints):
        err = max(err, float(np.abs(ja.parent_offset.position - jb.parent_offset.position).max()))
    assert err < 1e-9, err


def test_cli_refuses_a_marker_set_with_a_builtin_model(short_walk, tmp_path):
    ms = _data(MARKER_SET)
    proc = _kinefuse_cli("estimate", "arm7", short_walk, "--marker-set", ms, "--out", tmp_path / "x")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--marker-set" in lines[0] and "arm7" in lines[0] and str(ms) in lines[0], lines
    assert not (tmp_path / "x" / "states.csv").exists()


# ----------------------------------------------------------------------------------------------------------
# the written model
# ----------------------------------------------------------------------------------------------------------


def _strip_comment_and_name(written: bytes, name: str) -> bytes:
    head, _, rest = written.partition(b"\n")
    comment, _, rest = rest.partition(b"\n")
    assert comment.startswith(b"<!-- Written by kinefuse from ") and comment.endswith(b"-->")
    return head + b"\n" + rest.replace(f'name="{name}{NAME_SUFFIX}"'.encode(), f'name="{name}"'.encode(), 1)


def test_written_gait2354_has_the_marker_set_and_agrees_with_opensim(walk_result, tmp_path):
    res = walk_result
    written_files = res.write(tmp_path / "out")
    written = tmp_path / "out" / "gait2354_simbody_kinefuse.osim"
    assert written in written_files
    source = _data(GAIT)
    expected = parse_marker_set(_data(MARKER_SET))
    osim = read_osim(written)
    assert osim.name == read_osim(source).name + NAME_SUFFIX == "3DGaitModel2354" + NAME_SUFFIX
    assert [(m.name, m.body) for m in osim.markers] == [(n, b) for n, b, _ in expected]
    text = written.read_text()
    assert "39 marker(s) of the marker set" in text.splitlines()[1]
    # read again without the marker set: its priors are the estimates of the last frame
    assert reread_error(res, written) < 1e-9
    # the bytes: the original's, but for the comment, the name, the estimated <translation> lines and the
    # markers appended to the empty <objects /> of the MarkerSet (one per line, indented as OpenSim does)
    new = _strip_comment_and_name(written.read_bytes(), read_osim(source).name)
    at = new.index(b'<MarkerSet name="markerset">')
    start = new.index(b"<objects>", at)
    end = new.index(b"</objects>", start) + len(b"</objects>")
    block = new[start:end]
    objs = ET.fromstring(block)
    assert [mk.get("name") for mk in objs] == [n for n, _, _ in expected]
    assert [mk.findtext("socket_parent_frame") for mk in objs] == [f"/bodyset/{b}" for _, b, _ in expected]
    lines = block.split(b"\n")
    assert len(lines) == 39 + 2 and all(ln.startswith(b"\t\t\t\t<Marker name=") for ln in lines[1:-1])
    assert lines[-1] == b"\t\t\t</objects>"
    old = source.read_bytes().split(b"\n")
    restored = (new[:start] + b"<objects />" + new[end:]).split(b"\n")
    assert len(old) == len(restored)
    changed = [(a, b) for a, b in zip(old, restored) if a != b]
    estimated_joints = {n.split(".")[0] for n in res.output.layout.params.names if ".offset." in n}
    assert 0 < len(changed) <= len(estimated_joints)
    for a, b in changed:
        assert b"<translation>" in a and a.split(b"<translation>")[0] == b.split(b"<translation>")[0], (a, b)
    # estimated marker locations are the estimates, not the marker set's (some moved by more than a millimetre)
    moved = [float(np.abs(mk.location - loc).max()) for mk, (_, _, loc) in zip(osim.markers, expected)]
    assert max(moved) > 1e-3
    # OpenSim loads it; its markers are kinefuse's with the estimates (last: skipped without OpenSim)
    err = written_vs_estimate(res, written, -1, poses=3)
    assert err < 1e-9, err


# --- a stand-in Result on arm26 and a small OpenSim 3.x model: the writer's other paths ----------------------


def _arm26_variant(kind: str, tmp_path: Path) -> Path:
    text = _data(ARM26).read_text()
    if kind == "no_markerset":
        text, n = re.subn(r"\n\t\t<MarkerSet name=\"markerset\">.*?</MarkerSet>", "", text, flags=re.DOTALL)
        assert n == 1
    elif kind == "empty_objects":
        text, n = re.subn(r"(<MarkerSet name=\"markerset\">\s*)<objects>.*?</objects>", r"\1<objects />", text,
                          flags=re.DOTALL)
        assert n == 1
    path = tmp_path / f"arm26_{kind}.osim"
    path.write_text(text)
    return path


def _v3_model() -> str:
    """OpenSim 3.x layout: b1 pinned to ground, b2 pinned to b1; markers m1 (b1) and m2 (b2)."""
    def pin(name, parent, coord, loc):
        return (f'<PinJoint name="{name}"><parent_body>{parent}</parent_body><location_in_parent>{loc}'
                "</location_in_parent><orientation_in_parent>0.1 0.2 0.3</orientation_in_parent><location>0.01 0.02 0"
                "</location><orientation>0 0.1 0</orientation><CoordinateSet><objects><Coordinate "
                f'name="{coord}"><default_value>0</default_value><range>-1.5 1.5</range></Coordinate></objects>'
                "</CoordinateSet></PinJoint>")

    def body(name, joint=""):
        return (f'<Body name="{name}"><mass>1</mass><mass_center>0 0 0</mass_center><inertia_xx>0.1</inertia_xx>'
                "<inertia_yy>0.1</inertia_yy><inertia_zz>0.1</inertia_zz><inertia_xy>0</inertia_xy>"
                f"<inertia_xz>0</inertia_xz><inertia_yz>0</inertia_yz><Joint>{joint}</Joint></Body>")

    bodies = body("ground") + body("b1", pin("j1", "ground", "q1", "0 0.5 0")) + body("b2", pin("j2", "b1", "q2",
                                                                                             "0.1 -0.3 0.02"))
    markers = ('<Marker name="m1"><body>b1</body><location>0.05 -0.1 0.02</location><fixed>false</fixed></Marker>'
               '<Marker name="m2"><body>b2</body><location>0.01 -0.2 0.03</location><fixed>false</fixed></Marker>')
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="30000"><Model name="syn3">'
            f"<gravity>0 -9.80665 0</gravity><BodySet><objects>{bodies}</objects></BodySet>"
            f"<MarkerSet><objects>{markers}</objects></MarkerSet></Model></OpenSimDocument>\n")


def _v3_update() -> list[tuple[str, str, str, object]]:
    return [("m1", "body", "b2", [0.02, -0.05, 0.04]),  # moved
            ("m2", "body", "b2", [0.03, -0.25, 0.01]),  # same body, new location
            ("m3", "body", "b1", [-0.04, 0.02, 0.06])]  # appended


CASES = {"arm26": ("as_is", _arm26_update), "arm26_no_markerset": ("no_markerset", _arm26_update),
         "arm26_empty_objects": ("empty_objects", _arm26_update), "v3": ("v3", _v3_update)}


def _case(case: str, tmp_path: Path) -> tuple[Path, Path]:
    kind, update = CASES[case]
    if kind == "v3":
        src = tmp_path / "syn3.osim"
        src.write_text(_v3_model())
    else:
        src = _arm26_variant(kind, tmp_path)
    markers = list(update())
    ms = tmp_path / f"{case}_ms.xml"
    ms.write_text(_marker_set_xml(markers, 30000 if kind == "v3" else 40000))
    return src, ms


@pytest.mark.parametrize("case", list(CASES))
def test_written_model_is_opensims_update_marker_set_when_nothing_moved(case, tmp_path):
    """Estimates equal to the priors: the written file, in OpenSim, has the markers (bodies, locations, ground
    positions) of the original after OpenSim's updateMarkerSet; kinefuse reads it back as the merged model."""
    src, ms = _case(case, tmp_path)
    model = load_model(src, ms)
    written = write_estimated_osim(fake_result(model, 0.0), tmp_path / "written.osim")
    merged = read_marker_set(ms, read_osim(src))
    back = read_osim(written)
    assert [(m.name, m.body) for m in back.markers] == [(m.name, m.body) for m in merged.markers]
    for a, b in zip(back.markers, merged.markers):
        np.testing.assert_array_equal(a.location, b.location, err_msg=a.name)
    text = written.read_text()
    if case == "arm26_no_markerset":
        assert text.count("<MarkerSet") == 1 and src.read_text().count("<MarkerSet") == 0
    if case == "v3":
        assert "<socket_parent_frame>" not in text and text.count("<body>b2</body>") == 2
    opensim = _opensim()
    ref = opensim.Model(str(src))
    ref.updateMarkerSet(opensim.MarkerSet(str(ms)))
    rstate = ref.initSystem()
    out = opensim.Model(str(written))
    ostate = out.initSystem()
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    for _ in range(3):
        values = random_values(merged, rng)
        want = opensim_markers(ref, rstate, merged, values)
        got = opensim_markers(out, ostate, merged, values)
        assert sorted(got) == sorted(want)
        for name in want:
            assert np.abs(got[name] - want[name]).max() < 1e-12, name


@pytest.mark.parametrize("case", list(CASES))
def test_written_model_with_estimates_agrees_with_kinefuse(case, tmp_path):
    src, ms = _case(case, tmp_path)
    res = fake_result(load_model(src, ms), 0.01, seed=5)
    written = write_estimated_osim(res, tmp_path / "estimated.osim", frame=1)
    assert reread_error(res, written, 1) < 1e-12
    # OpenSim 4.6 rounds a 3.x file's <location_in_parent> to 6 significant digits when it updates it (see
    # test_osim_write): a tolerance for that there, not for the writer
    assert written_vs_estimate(res, written, 1) < (1e-5 if case == "v3" else 1e-9)


# --- the writer against OpenSim's updateMarkerSet: ground markers and <fixed> flags of the marker set ---


def test_written_model_keeps_a_marker_set_marker_on_ground(tmp_path):
    src = _data(ARM26)
    ms = tmp_path / "ms.xml"
    ms.write_text(_marker_set_xml(_arm26_update()))
    written = write_estimated_osim(fake_result(load_model(src, ms), 0.0), tmp_path / "written.osim")
    assert "lab_origin" in read_osim(written).marker_names


def test_written_model_keeps_the_marker_sets_fixed_flag(tmp_path):
    src = _data(ARM26)
    ms = tmp_path / "ms.xml"
    ms.write_text(_marker_set_xml([("new_on_humerus", "body", "r_humerus", [0.03, -0.15, 0.04])])
                  .replace("<fixed>false</fixed>", "<fixed>true</fixed>"))
    assert read_marker_set(ms, read_osim(src)).marker("new_on_humerus").fixed is True
    written = write_estimated_osim(fake_result(load_model(src, ms), 0.0), tmp_path / "written.osim")
    assert read_osim(written).marker("new_on_humerus").fixed is True
