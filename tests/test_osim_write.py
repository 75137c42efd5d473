"""The estimated model written back as ``.osim`` (kinefuse.io.osim_write).

On the shared arm26 and gait2354 (subject01) models, each estimated from its TRC with ``calibration="all"``:

* the written file, read again (``load_model``), has as its prior means exactly the estimated segment offsets and
  marker positions of the chosen frame (to 1e-9; measured 0: bit for bit, last frame and frame 40);
* OpenSim 4.6 loads it, and at 10 random coordinate values its markers in ground equal kinefuse's forward
  kinematics with the estimated offsets and marker positions (to 1e-6 m; measured 2.2e-16 m on arm26, 8.9e-16 m
  on gait2354);
* only the estimated ``<translation>`` / ``<location>`` lines, the model name and the added comment differ from
  the original file (everything else byte for byte);
* with ``calibration="off"`` (nothing estimated) the geometry equals the original's (1e-12; in fact the bytes
  are the original's but for the comment and the name).

Also, with a stand-in for a Result (random estimates of every offset and marker), the cases the shared files do
not have: a joint whose parent frame is the body itself, a parent frame another marker also uses, an offset frame
on an offset frame, a marker on an offset frame, a joint without coordinates (kinefuse folds its constant shift
into the offset), and the OpenSim 3.x layout (``<location_in_parent>``, a missing ``<location>``); and the errors.
Real data come from ``shared/data`` (skipped when absent); OpenSim only where used (skipped without it).
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import kinefuse
from kinefuse.api import load_model
from kinefuse.io.markers import label_to_name
from kinefuse.io.osim import coordinate_values, read_osim
from kinefuse.io.osim_model import kept_bodies
from kinefuse.io.osim_write import NAME_SUFFIX, write_estimated_osim
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError
from osim_xml import data as _data, estimated_geometry
from osim_xml import coord as _coord, pof as _pof, vec as _v, vec3 as _vec3

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

CASES = {
    "arm26": ("arm26_smoke/arm26.osim", "arm26_smoke/arm26_elbow_flex.trc"),
    "gait2354": ("gait2354_walk/subject01_simbody.osim", "gait2354_walk/subject01_walk1.trc"),
}


@functools.cache
def _estimate(case: str, calibration: str):
    osim, trc = CASES[case]
    return kinefuse.estimate(load_model(_data(osim)), _data(trc), calibration=calibration)


def _estimate_or_skip(case: str, calibration: str):
    for rel in CASES[case]:
        _data(rel)
    return _estimate(case, calibration)


# ----------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------


def reread_error(result, written: Path, frame: int) -> float:
    """Max |prior of the written file - estimate| over offsets and marker positions."""
    offsets, params = estimated_geometry(result, frame)
    again = load_model(written)
    assert again.body.segment_names == result.model.body.segment_names
    assert again.body.coord_names == result.model.body.coord_names
    assert [s.name for s in again.sensors] == [s.name for s in result.model.sensors]
    err = float(np.abs(again.body.offsets - offsets).max())
    for s in again.sensors:
        err = max(err, float(np.abs(s.mean - params[s.name]).max()))
    return err


def opensim_error(result, written: Path, frame: int, poses: int = 10) -> float:
    """Max |OpenSim marker in ground - kinefuse prediction with the estimates| at ``poses`` random poses."""
    opensim = pytest.importorskip("opensim", reason="OpenSim Python bindings not installed (oracle test)")
    opensim.Logger.setLevelString("error")
    offsets, params = estimated_geometry(result, frame)
    body = result.model.body
    osim = read_osim(written)
    m = opensim.Model(str(written))
    state = m.initSystem()
    cs, ms = m.getCoordinateSet(), m.getMarkerSet()
    dependent = set(osim.dependent_coordinates())
    kept = set(kept_bodies(osim))
    compared = [mk for mk in osim.markers if mk.body in kept]
    assert len(compared) == len(result.model.sensors)
    rng = np.random.default_rng(zlib.crc32(str(written.name).encode()))
    worst = 0.0
    for _ in range(poses):
        q = {c.name: rng.uniform(*c.range) for c in osim.coordinates if not c.locked and c.name not in dependent}
        values = coordinate_values(osim, q)
        for c in osim.coordinates:
            if not c.locked:
                cs.get(c.name).setValue(state, float(values[c.name]), False)
        m.realizePosition(state)
        qk = np.array([float(values[n.split(".", 1)[1]]) for n in body.coord_names])
        kin = forward(body, qk, offsets=offsets)
        for mk in compared:
            sensor = result.model.sensor(label_to_name(mk.name))
            got = _vec3(ms.get(mk.name).getLocationInGround(state))
            worst = max(worst, float(np.abs(sensor.predict(body, kin, params[sensor.name]) - got).max()))
    return worst


def geometry_difference(a: Path, b: Path) -> float:
    """Max difference of the parsed joint offsets and marker locations of two files (same structure)."""
    ma, mb = read_osim(a), read_osim(b)
    assert [j.name for j in ma.joints] == [j.name for j in mb.joints]
    assert [(m.name, m.body) for m in ma.markers] == [(m.name, m.body) for m in mb.markers]
    err = 0.0
    for ja, jb in zip(ma.joints, mb.joints):
        assert (ja.parent, ja.child) == (jb.parent, jb.child)
        for oa, ob in ((ja.parent_offset, jb.parent_offset), (ja.child_offset, jb.child_offset)):
            err = max(err, float(np.abs(oa.position - ob.position).max()),
                      float(np.abs(oa.rotation - ob.rotation).max()))
    for ka, kb in zip(ma.markers, mb.markers):
        err = max(err, float(np.abs(ka.location - kb.location).max()))
    return err


def _strip_comment_and_name(written: bytes, name: str) -> bytes:
    head, _, rest = written.partition(b"\n")
    comment, _, rest = rest.partition(b"\n")
    assert comment.startswith(b"<!-- Written by kinefuse from ") and comment.endswith(b"-->")
    return head + b"\n" + rest.replace(f'name="{name}{NAME_SUFFIX}"'.encode(), f'name="{name}"'.encode(), 1)


# ----------------------------------------------------------------------------------------------------------
# the shared models, estimated
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case, frame", [("arm26", -1), ("arm26", 40), ("gait2354", -1)])
def test_written_model_holds_the_estimates(case, frame, tmp_path):
    res = _estimate_or_skip(case, "all")
    names = res.output.layout.params.names
    assert any(".offset." in n for n in names) and any(".position." in n for n in names)
    written = write_estimated_osim(res, tmp_path / f"{case}_estimated.osim", frame=frame)
    assert written == tmp_path / f"{case}_estimated.osim"
    err = reread_error(res, written, frame)
    assert err < 1e-9, err
    osim = read_osim(written)
    assert osim.name == read_osim(res.model.source).name + NAME_SUFFIX
    text = written.read_text()
    k = frame % len(res.time)
    assert f"from {res.model.source}" in text.splitlines()[1] and f"frame {k} of {len(res.time)}" in text


@pytest.mark.parametrize("case", list(CASES))
def test_opensim_loads_the_written_model_and_agrees(case, tmp_path):
    res = _estimate_or_skip(case, "all")
    written = write_estimated_osim(res, tmp_path / f"{case}_estimated.osim")
    err = opensim_error(res, written, -1)
    assert err < 1e-6, err


@pytest.mark.parametrize("case", list(CASES))
def test_only_the_estimated_lines_change(case, tmp_path):
    res = _estimate_or_skip(case, "all")
    written = write_estimated_osim(res, tmp_path / f"{case}_estimated.osim")
    source = Path(res.model.source)
    name = read_osim(source).name
    old = source.read_bytes().split(b"\n")
    new = _strip_comment_and_name(written.read_bytes(), name).split(b"\n")
    assert len(old) == len(new)
    changed = [(a, b) for a, b in zip(old, new) if a != b]
    assert changed
    for a, b in changed:
        tag = b"<translation>" if b"<translation>" in a else b"<location>"
        assert tag in a and a.split(tag)[0] == b.split(tag)[0], (a, b)  # same element, same indentation
    osim = read_osim(source)
    joints = {s.split(".")[0] for s in res.output.layout.params.names if ".offset." in s}
    # (the estimated placements of markers with a reading in the trial: one without any keeps its prior exactly,
    # as its parameters are all held, and its line is the original's)
    markers = {s.split(".")[0] for s in res.output.layout.params.names if ".position." in s
               and res.output.residual_count.get(s.split(".")[0], 0)}
    assert sum(b"<translation>" in a for a, _ in changed) == len(joints)
    assert sum(b"<location>" in a for a, _ in changed) == len(markers) <= len(osim.markers)


@pytest.mark.parametrize("case", list(CASES))
def test_nothing_estimated_writes_the_original_geometry(case, tmp_path):
    res = _estimate_or_skip(case, "off")
    assert res.output.layout.params.names == ()
    written = write_estimated_osim(res, tmp_path / f"{case}_off.osim")
    source = Path(res.model.source)
    assert geometry_difference(source, written) < 1e-12
    name = read_osim(source).name
    assert _strip_comment_and_name(written.read_bytes(), name) == source.read_bytes()
    assert read_osim(written).name == name + NAME_SUFFIX


# ----------------------------------------------------------------------------------------------------------
# what the shared files do not have: a stand-in Result on synthetic models
# ----------------------------------------------------------------------------------------------------------


def _axis(name: str, coord: str, axis, fn: str) -> str:
    fn = fn.replace(">", ' name="function">', 1)
    return f'<TransformAxis name="{name}"><coordinates>{coord}</coordinates><axis>{_v(axis)}</axis>{fn}</TransformAxis>'


def v4_model(bare: bool = False) -> str:
    """b1 Free on ground; b2 Pin whose parent frame is the body b1 itself (``bare``: and its child frame the body
    b2, the joint without ``<frames>``); b3 Pin whose parent frame sits on an
    offset frame of b2 (which a marker also uses); b4 Ball whose parent frame a marker also uses; b5 a Custom
    joint whose only coordinate is locked (kinefuse: fixed, its constant turn and shift folded into the offset);
    a marker with a dot in its name; one on ground. Multi-line and indented with tabs, as OpenSim writes."""
    rng = np.random.default_rng(3)

    def r(s: float = 1.0):
        return rng.uniform(-1, 1, 3) * s

    def body(name: str, components: str = "") -> str:
        comp = f"\n\t\t\t\t\t<components>{components}</components>" if components else ""
        return (f'\n\t\t\t\t<Body name="{name}">\n\t\t\t\t\t<mass>1</mass>\n\t\t\t\t\t<mass_center>0 0 0</mass_center>'
                f"\n\t\t\t\t\t<inertia>0.1 0.1 0.1 0 0 0</inertia>{comp}\n\t\t\t\t</Body>")

    def joint(tag: str, name: str, parent_ref: str, frames: list[str], coords: str, extra: str = "",
              child_ref: str = "") -> str:
        inner = "".join(f"\n\t\t\t\t\t\t{f}" for f in frames)
        holder = f"\n\t\t\t\t\t<frames>{inner}\n\t\t\t\t\t</frames>" if frames else ""
        return (f'\n\t\t\t\t<{tag} name="{name}">\n\t\t\t\t\t<socket_parent_frame>{parent_ref}</socket_parent_frame>'
                f"\n\t\t\t\t\t<socket_child_frame>{child_ref or name + '_c'}</socket_child_frame>"
                f"\n\t\t\t\t\t<coordinates>{coords}</coordinates>{extra}{holder}\n\t\t\t\t</{tag}>")

    def child(name: str, b: str) -> str:
        return _pof(f"{name}_c", f"/bodyset/{b}", r(0.1), r())

    lin = "<LinearFunction><coefficients>1 0</coefficients></LinearFunction>"
    st5 = ("<SpatialTransform>" + _axis("rotation1", "lk", [0, 0, 1], lin)
           + _axis("rotation2", "", [1, 0, 0], "<Constant><value>0.2</value></Constant>")
           + _axis("rotation3", "", [0, 1, 0], "<Constant><value>0</value></Constant>")
           + _axis("translation1", "", [1, 0, 0], "<Constant><value>0.05</value></Constant>")
           + _axis("translation2", "", [0, 1, 0], "<Constant><value>-0.03</value></Constant>")
           + _axis("translation3", "", [0, 0, 1], "<Constant><value>0</value></Constant>") + "</SpatialTransform>")
    joints = [
        joint("FreeJoint", "j1", "j1_p", [_pof("j1_p", "/ground", r(0.2), r()), child("j1", "b1")],
              "".join(_coord(n, 0.1, (-1, 1)) for n in ("rx", "ry", "rz", "tx", "ty", "tz"))),
        joint("PinJoint", "j2", "/bodyset/b1", [] if bare else [child("j2", "b2")], _coord("pin2", 0.2, (-2, 2)),
              child_ref="/bodyset/b2" if bare else ""),
        joint("PinJoint", "j3", "j3_p", [_pof("j3_p", "/bodyset/b2/b2_site", r(0.1), r()), child("j3", "b3")],
              _coord("pin3", -0.3, (-2, 2))),
        joint("BallJoint", "j4", "j4_p", [_pof("j4_p", "/bodyset/b3", r(0.2), r()), child("j4", "b4")],
              "".join(_coord(n) for n in ("bx", "by", "bz"))),
        joint("CustomJoint", "j5", "j5_p", [_pof("j5_p", "/bodyset/b4", r(0.2), r()), child("j5", "b5")],
              _coord("lk", 0.3, (-1, 1), locked=True), "\n\t\t\t\t\t" + st5),
    ]
    bodies = [body("b1"), body("b2", _pof("b2_site", "/bodyset/b2", r(0.1), r())), body("b3"), body("b4"),
              body("b5")]

    def marker(name: str, frame: str) -> str:
        return (f'\n\t\t\t\t<Marker name="{name}">\n\t\t\t\t\t<socket_parent_frame>{frame}</socket_parent_frame>'
                f"\n\t\t\t\t\t<location>{_v(r(0.2))}</location>\n\t\t\t\t\t<fixed>false</fixed>\n\t\t\t\t</Marker>")

    markers = [marker(f"m{i}", f"/bodyset/b{i}") for i in range(1, 6)]
    markers += [marker("R.SITE", "/bodyset/b2/b2_site"), marker("m_jf", "/jointset/j4/j4_p"),
                marker("m_ground", "/ground")]
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">\n\t<Model name="syn4">'
            '\n\t\t<!--ground-->\n\t\t<Ground name="ground"/>\n\t\t<gravity>0 -9.80665 0</gravity>'
            f'\n\t\t<BodySet name="bodyset">\n\t\t\t<objects>{"".join(bodies)}\n\t\t\t</objects>\n\t\t</BodySet>'
            f'\n\t\t<JointSet name="jointset">\n\t\t\t<objects>{"".join(joints)}\n\t\t\t</objects>\n\t\t</JointSet>'
            f'\n\t\t<MarkerSet name="markerset">\n\t\t\t<objects>{"".join(markers)}\n\t\t\t</objects>'
            "\n\t\t</MarkerSet>\n\t</Model>\n</OpenSimDocument>\n")


def v3_model() -> str:
    """The OpenSim 3.x layout: joints nested in their child bodies (one without ``<location_in_parent>``), markers
    on ``<body>`` (one without ``<location>``)."""
    rng = np.random.default_rng(8)

    def r(s: float = 1.0):
        return np.round(rng.uniform(-1, 1, 3) * s, 5)

    def body3(name: str, joint: str = "") -> str:
        return (f'<Body name="{name}"><mass>1</mass><mass_center>0 0 0</mass_center><inertia_xx>0.1</inertia_xx>'
                "<inertia_yy>0.1</inertia_yy><inertia_zz>0.1</inertia_zz><inertia_xy>0</inertia_xy>"
                f"<inertia_xz>0</inertia_xz><inertia_yz>0</inertia_yz><Joint>{joint}</Joint></Body>")

    def pin(name: str, parent: str, coord: str, location_in_parent: bool = True) -> str:
        lip = f"<location_in_parent>{_v(r(0.2))}</location_in_parent>" if location_in_parent else ""
        return (f'<PinJoint name="{name}"><parent_body>{parent}</parent_body>{lip}'
                f"<orientation_in_parent>{_v(r())}</orientation_in_parent><location>{_v(r(0.1))}</location>"
                f"<orientation>{_v(r())}</orientation><CoordinateSet><objects>{_coord(coord)}</objects>"
                "</CoordinateSet><reverse>false</reverse></PinJoint>")

    bodies = [body3("ground"), body3("b1", pin("j1", "ground", "q1")), body3("b2", pin("j2", "b1", "q2")),
              body3("b3", pin("j3", "b2", "q3", location_in_parent=False))]
    markers = "".join(f'<Marker name="m{b}"><body>b{b}</body><location>{_v(r(0.2))}</location>'
                      "<fixed>false</fixed></Marker>" for b in (1, 2, 3))
    markers += '<Marker name="m_origin"><body>b3</body><fixed>false</fixed></Marker>'
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="30000"><Model name="syn3">'
            f"<gravity>0 -9.80665 0</gravity><BodySet><objects>{''.join(bodies)}</objects></BodySet>"
            f"<MarkerSet><objects>{markers}</objects></MarkerSet></Model></OpenSimDocument>\n")


@dataclass
class _Params:
    names: tuple[str, ...]


@dataclass
class _Layout:
    params: _Params


@dataclass
class _Output:
    layout: _Layout


@dataclass
class FakeResult:
    """What ``write_estimated_osim`` reads of a Result: every offset (but the roots') and marker position estimated,
    a random 1 cm from the prior, over 5 frames."""

    model: object
    output: _Output
    time: np.ndarray
    values: dict

    def value(self, name: str) -> np.ndarray:
        return self.values[name]

    @staticmethod
    def of(path: Path, seed: int = 0) -> FakeResult:
        model = load_model(path)
        rng = np.random.default_rng(seed)
        values = {}
        body = model.body
        for i, seg in enumerate(body.segments):
            if seg.parent >= 0:
                for c, ax in enumerate("xyz"):
                    values[f"{seg.name}.offset.{ax}"] = body.offsets[i, c] + rng.normal(0, 0.01, 5)
        for s in model.sensors:
            for c, pn in enumerate(s.qualified_param_names()):
                values[pn] = s.mean[c] + rng.normal(0, 0.01, 5)
        return FakeResult(model, _Output(_Layout(_Params(tuple(values)))), np.arange(5) * 0.01, values)


@pytest.mark.parametrize("layout", ["v4", "v4_bare", "v3"])
def test_frames_the_shared_files_lack_and_the_3x_layout(layout, tmp_path):
    src = tmp_path / f"syn_{layout}.osim"
    src.write_text({"v4": v4_model(), "v4_bare": v4_model(bare=True), "v3": v3_model()}[layout])
    res = FakeResult.of(src)
    written = write_estimated_osim(res, tmp_path / f"syn_{layout}_estimated.osim", frame=2)
    assert reread_error(res, written, 2) < 1e-12
    text = written.read_text()
    if layout != "v3":
        m = read_osim(written)
        assert [m.joint(j).parent for j in ("j2", "j3", "j4", "j5")] == ["b1", "b2", "b3", "b4"]
        # j2 (body as parent) and j4 (parent frame shared with a marker) got new frames; j3's and j5's edited
        assert "<socket_parent_frame>b1_offset</socket_parent_frame>" in text
        assert "<socket_parent_frame>b3_offset</socket_parent_frame>" in text
        assert text.count("<PhysicalOffsetFrame") == src.read_text().count("<PhysicalOffsetFrame") + 2
        new_frame = '<frames><PhysicalOffsetFrame name="b1_offset">' if layout == "v4_bare" else (
            '\n\t\t\t\t\t\t<PhysicalOffsetFrame name="b1_offset">')  # in the siblings' indentation
        assert "<!--ground-->" in text and new_frame in text
        assert text.count("<frames>") == 5 and "\n\t\t\t\t\t<frames>" in text
        before = read_osim(src)
        for mk in ("R.SITE", "m_jf"):  # markers on the unchanged offset frames: same frames, new body locations
            assert m.marker(mk).body == before.marker(mk).body
        assert "m_ground" in m.marker_names
        np.testing.assert_array_equal(m.marker("m_ground").location, before.marker("m_ground").location)
        assert opensim_error(res, written, 2) < 1e-6
    else:
        assert text.count("<location_in_parent>") == 3 and text.count("<location>") == 4 + 3
        # OpenSim 4.6 updating a 3.x file rounds <location_in_parent> to 6 significant digits (measured 4.7e-7 m
        # here; the original file, with 5 decimals, agrees to 1e-16): a tolerance for that, not for the writer
        assert opensim_error(res, written, 2) < 1e-5


def test_held_values_keep_their_text(tmp_path):
    """An estimate equal to the prior (a held combination) leaves its element untouched, byte for byte."""
    path = _data(CASES["arm26"][0])
    res = FakeResult.of(path)
    model = res.model
    seg = model.body.segment_names[1]
    i = model.body.segment_index(seg)
    for c, ax in enumerate("xyz"):
        res.values[f"{seg}.offset.{ax}"] = np.full(5, model.body.offsets[i, c])
    s = model.sensors[0]
    for c, pn in enumerate(s.qualified_param_names()):
        res.values[pn] = np.full(5, s.mean[c])
    written = write_estimated_osim(res, tmp_path / "arm26_held.osim")
    old, new = path.read_text(), written.read_text()
    assert old.count("<translation>") == new.count("<translation>")
    osim = read_osim(path)
    held_joint = next(j for j in osim.joints if j.child == seg)
    held_marker = next(mk for mk in osim.markers if label_to_name(mk.name) == s.name)
    again = read_osim(written)
    np.testing.assert_array_equal(again.joint(held_joint.name).parent_offset.position,
                                  held_joint.parent_offset.position)
    np.testing.assert_array_equal(again.marker(held_marker.name).location, held_marker.location)
    assert geometry_difference(path, written) > 1e-4  # the others did change
    assert reread_error(res, written, -1) < 1e-12


def test_errors(tmp_path):
    path = _data(CASES["arm26"][0])
    res = FakeResult.of(path)
    with pytest.raises(IndexError):
        write_estimated_osim(res, tmp_path / "x.osim", frame=5)
    with pytest.raises(SpecError, match="source file"):
        write_estimated_osim(res, path)
    toml = FakeResult(type("M", (), {"source": "model.toml", "sensors": ()})(), res.output, res.time, res.values)
    with pytest.raises(SpecError, match="not read from an OpenSim"):
        write_estimated_osim(toml, tmp_path / "x.osim")
    res.values["nosuch.offset.x"] = np.zeros(5)
    res.output.layout.params.names += ("nosuch.offset.x",)
    with pytest.raises(SpecError, match="'nosuch'"):
        write_estimated_osim(res, tmp_path / "x.osim")
    assert not (tmp_path / "x.osim").exists()
