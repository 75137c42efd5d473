"""Write an estimation's segment offsets and marker placements back into its OpenSim model (``.osim``).

:func:`write_estimated_osim` takes the ``.osim`` file a :class:`~kinefuse.api.Result`'s model was read from
(``result.model.source``) and writes a copy in which every *estimated* joint offset and marker position has the
value estimated at one frame, so the calibrated model can be used in OpenSim (IK, scaling, ID, ...).

What changes, in the mapping of :mod:`kinefuse.io.osim_model` (a segment's frame is its joint's child-side frame
M; ``X_BM = (R_BM, p_BM)`` is that frame in the body B):

* **Joint offsets.** kinefuse's ``<segment>.offset`` ``o`` is the joint's parent-side frame F expressed in the
  parent segment's frame: the parent body P's new ``p_PF = R_PM (o − c) + p_PM`` (``R_PM, p_PM`` the child-side
  offset of P's own joint, the identity for ground; ``c = 0`` except for a joint without coordinates, whose
  constant shift kinefuse folds into its offset: ``c = R_PMᵀ R_PF t``). It is computed as
  ``p_PF + R_PM (o − o₀)`` from the file's ``p_PF`` and the offset ``o₀`` the file gives kinefuse, which is the
  same. The orientation of F is not estimated and is kept.

  - OpenSim 4 layout: the ``<translation>`` of the ``PhysicalOffsetFrame`` that the joint's
    ``socket_parent_frame`` names (a frame on another offset frame: the translation in that frame). Where the
    joint's parent frame is the body itself, or an offset frame that anything else also uses (another joint, a
    marker, another offset frame, any other ``socket_*`` naming it), that frame is left alone and a new
    ``PhysicalOffsetFrame`` (on the body, same orientation) is added to the joint's ``<frames>``, the joint's
    socket then naming it. (Every shared model has each joint owning its parent-side frame, on a body.)
  - OpenSim 3.x layout: the joint's ``<location_in_parent>`` (added where the joint has none). kinefuse reads it
    back exactly; OpenSim 4.6, updating a 3.x file when it loads it, rounds ``<location_in_parent>`` to 6
    significant digits (measured: marker positions off by up to 5e-7 m). Save such a model in OpenSim 4 layout
    (OpenSim's ``Model.print``) before estimating to keep full precision there.

* **Markers.** kinefuse's ``<sensor>.position`` ``x_M`` is the marker in its segment's frame; the body point is
  ``x_B = R_BM x_M + p_BM`` (again written as ``x_B + R_BM (x_M − x_M₀)``). The marker's ``<location>`` is in the
  frame its ``socket_parent_frame`` names: ``x_B`` for a body, ``R_BQᵀ (x_B − p_BQ)`` for an offset frame Q
  (3.x: the ``<body>``'s frame); a marker without ``<location>`` gets one. A marker sensor is
  ``label_to_name`` of the OpenSim marker name. Offset frames that markers sit on are never moved (a joint frame
  a marker also uses gets a new frame, above), so no other marker moves with an edited joint.

* Only the components the estimation estimated change (others keep their text byte for byte; an estimated vector
  equal to the file's value bit for bit is not rewritten either). kinefuse reports a combination the data cannot
  determine at its prior, which is the file's value, so it comes back unchanged up to rounding. New numbers are
  written as Python's ``repr`` (the shortest text that reads back as the same double).
* The model's name gets the suffix ``_kinefuse``; an XML comment after the XML declaration says that kinefuse
  wrote the file, from which file, and which frame's values it holds.

Everything else is kept byte for byte, comments and formatting included: the file is parsed with expat for
the byte positions of the elements, and only the edited elements' text is replaced (new elements are inserted
in the indentation of their siblings). Other sensors' parameters (IMU placements, ...) are not written. The
original file is never overwritten.
"""

from __future__ import annotations

import re
from dataclasses import replace
import xml.etree.ElementTree as ET
from pathlib import Path
from xml.parsers import expat
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from ..model.spec import SpecError
from .markers import label_to_name
from .osim import (
    OsimModel,
    OsimOffset,
    _children,
    _Frame,
    _Frames,
    _normpath,
    _Reader,
    _set_name,
    _set_objects,
    read_marker_set,
    read_osim,
)
from .osim_model import osim_spec

__all__ = ["NAME_SUFFIX", "write_estimated_osim"]

NAME_SUFFIX = "_kinefuse"
"""Appended to the model's name in the written file."""

_AXES = ("x", "y", "z")
_SOCKET_TAGS = {
    "parent": ("socket_parent_frame", "socket_parent_frame_connectee_name", "connector_parent_frame_connectee_name"),
    "child": ("socket_child_frame", "socket_child_frame_connectee_name", "connector_child_frame_connectee_name"),
    "marker": ("socket_parent_frame", "socket_parent_frame_connectee_name"),
    "frame": ("socket_parent", "socket_parent_connectee_name"),
}


def _num(v: np.ndarray) -> str:
    return " ".join(repr(float(x)) for x in v)


# ----------------------------------------------------------------------------------------------------------
# the document: an ElementTree for reading, byte spans for writing
# ----------------------------------------------------------------------------------------------------------


class _Doc:
    """The file's bytes, an ElementTree of them (no comments) and each element's byte span; edits are collected
    and applied to the bytes, so everything not edited stays byte for byte."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        # id(element) -> (start of start tag, end of start tag, start of end tag or -1 if empty, end of element)
        self.spans: dict[int, tuple[int, int, int, int]] = {}
        self.edits: list[tuple[int, int, int, bytes]] = []  # (start, end, sequence, replacement)
        m = re.match(rb"(?:\xef\xbb\xbf)?\s*<\?xml[^>]*encoding\s*=\s*[\"']([A-Za-z0-9._\-]+)[\"']", data)
        self.encoding = m.group(1).decode("ascii") if m else "utf-8"
        builder = ET.TreeBuilder()
        parser = expat.ParserCreate()
        parser.buffer_text = True
        stack: list[int] = []

        def start(tag: str, attrs: dict) -> None:
            builder.start(tag, attrs)
            stack.append(parser.CurrentByteIndex)

        def end(tag: str) -> None:
            el = builder.end(tag)
            s = stack.pop()
            ste = self._tag_end(s)
            if data[ste - 2:ste - 1] == b"/":  # <tag ... />
                self.spans[id(el)] = (s, ste, -1, ste)
            else:
                ets = parser.CurrentByteIndex
                self.spans[id(el)] = (s, ste, ets, data.index(b">", ets) + 1)

        parser.StartElementHandler = start
        parser.EndElementHandler = end
        parser.CharacterDataHandler = builder.data
        parser.Parse(data, True)
        self.root = builder.close()

    def _tag_end(self, s: int) -> int:
        """The position after the ``>`` closing the tag that starts at ``s`` (quotes respected)."""
        data, i, quote = self.data, s, 0
        while True:
            c = data[i]
            if quote:
                if c == quote:
                    quote = 0
            elif c in (0x22, 0x27):
                quote = c
            elif c == 0x3E:
                return i + 1
            i += 1

    def _enc(self, text: str) -> bytes:
        return text.encode(self.encoding, errors="xmlcharrefreplace")

    def _edit(self, start: int, end: int, text: bytes) -> None:
        self.edits.append((start, end, len(self.edits), text))

    def set_text(self, el: ET.Element, text: str) -> None:
        """Replace the element's content (it has no child elements) by ``text``."""
        s, ste, ets, e = self.spans[id(el)]
        body = self._enc(escape(text))
        if ets < 0:
            head = self.data[s:ste - 2].rstrip()
            self._edit(s, e, head + b">" + body + self._enc(f"</{el.tag}>"))
        else:
            self._edit(ste, ets, body)
        el.text = text

    def set_attribute(self, el: ET.Element, name: str, value: str) -> None:
        s, ste, _, _ = self.spans[id(el)]
        tag = self.data[s:ste]
        new = self._enc(f"{name}={quoteattr(value)}")
        m = re.search(rb"\s" + re.escape(name.encode()) + rb"\s*=\s*(\"[^\"]*\"|'[^']*')", tag)
        if m:
            self._edit(s + m.start() + 1, s + m.end(), new)
        else:
            at = s + 1 + len(el.tag.encode())
            self._edit(at, at, b" " + new)
        el.set(name, value)

    def _indent(self, pos: int) -> bytes:
        """The blanks that open the line ``pos`` is on, if only blanks precede ``pos`` on it."""
        i = pos
        while i > 0 and self.data[i - 1] in b" \t":
            i -= 1
        return self.data[i:pos] if i == 0 or self.data[i - 1] in b"\r\n" else b""

    def add_child(self, el: ET.Element, xml: str | list[str]) -> None:
        """Insert the element ``xml`` (or the elements of a list, each on its own line) as ``el``'s last
        child(ren), indented as its siblings. Call it once per element ``el``."""
        s, ste, ets, e = self.spans[id(el)]
        own = self._indent(s)
        kids = _children(el)
        step = (self._indent(self.spans[id(kids[0])][0]) if kids else b"") or own + (b"\t" if b"\t" in own or
                                                                                       not own else b"  ")
        newline = b"\r\n" if b"\r\n" in self.data[:4096] else b"\n"
        body = (newline + step if own else b"").join(self._enc(x) for x in ([xml] if isinstance(xml, str) else xml))
        if ets < 0:  # <el ... />
            if own:
                self._edit(s, e, self.data[s:ste - 2].rstrip() + b">" + newline + step + body + newline + own
                           + self._enc(f"</{el.tag}>"))
            else:
                self._edit(s, e, self.data[s:ste - 2].rstrip() + b">" + body + self._enc(f"</{el.tag}>"))
            return
        i = ets
        while i > ste and self.data[i - 1] in b" \t":
            i -= 1
        if i > ste and self.data[i - 1] in b"\r\n":  # the end tag on its own line
            self._edit(i, i, step + body + newline)
        else:
            self._edit(ets, ets, body)

    def insert_comment(self, text: str) -> None:
        text = " ".join(text.split()).replace("--", "- -")
        m = re.match(rb"(?:\xef\xbb\xbf)?\s*<\?xml[^>]*\?>", self.data)
        newline = b"\r\n" if b"\r\n" in self.data[:4096] else b"\n"
        comment = self._enc(f"<!-- {text} -->")
        if m:
            self._edit(m.end(), m.end(), newline + comment)
        else:
            at = 3 if self.data.startswith(b"\xef\xbb\xbf") else 0
            self._edit(at, at, comment + newline)

    def result(self) -> bytes:
        out, pos = [], 0
        for start, end, _, text in sorted(self.edits):
            if start < pos:
                raise AssertionError("overlapping edits")  # (a bug: each element is edited once)
            out += [self.data[pos:start], text]
            pos = end
        out.append(self.data[pos:])
        return b"".join(out)


# ----------------------------------------------------------------------------------------------------------
# OpenSim 4 frames, with the elements they come from
# ----------------------------------------------------------------------------------------------------------


class _ElementFrames(_Frames):
    """The reader's frame registry (same paths, same resolution), also keeping each offset frame's element."""

    def __init__(self, reader: _Reader) -> None:
        super().__init__(reader)
        self.elements: dict[str, ET.Element] = {}

    def add_offsets(self, owner_path: str, holder: ET.Element | None, where: str) -> None:
        super().add_offsets(owner_path, holder, where)  # registers the nested ones through this method
        for el in _children(holder):
            if el.tag == "PhysicalOffsetFrame":
                self.elements[_normpath(owner_path, el.get("name", ""))] = el


def _socket(el: ET.Element, kind: str) -> ET.Element | None:
    """The socket element the reader follows (the first of the known tags with text)."""
    for tag in _SOCKET_TAGS[kind]:
        sub = el.find(tag)
        if sub is not None and (sub.text or "").strip():
            return sub
    return None


class _V4:
    """An OpenSim 4 model: its joints' parent frames and markers' frames, and who uses which offset frame."""

    def __init__(self, r: _Reader, mel: ET.Element) -> None:
        frames = self.frames = _ElementFrames(r)
        ground_el = mel.find("Ground")
        self.ground_path = f"/{'ground' if ground_el is None else ground_el.get('name', 'ground')}"
        frames.add_body(self.ground_path, "ground")
        if ground_el is not None:
            frames.add_offsets(self.ground_path, ground_el.find("components"), "ground")
        body_set = mel.find("BodySet")
        bset = _set_name(body_set, "bodyset")
        self.body_path = {"ground": self.ground_path}
        for b in _set_objects(body_set):
            if b.tag == "Body":
                name = b.get("name", "")
                self.body_path[name] = f"/{bset}/{name}"
                frames.add_body(self.body_path[name], name)
                frames.add_offsets(self.body_path[name], b.find("components"), f"body {name!r}")
        frames.add_offsets("/", mel.find("components"), "model")
        cset = mel.find("ComponentSet")
        frames.add_offsets(f"/{_set_name(cset, 'componentset')}", None if cset is None else cset.find("objects"),
                           "ComponentSet")
        joint_set = mel.find("JointSet")
        jset = _set_name(joint_set, "jointset")
        self.joints: dict[str, tuple[ET.Element, str]] = {}  # name -> (element, path)
        for jel in _set_objects(joint_set):
            jpath = f"/{jset}/{jel.get('name', '')}"
            self.joints[jel.get("name", "")] = (jel, jpath)
            frames.add_offsets(jpath, jel.find("frames"), f"joint {jel.get('name', '')!r}")
        mset = mel.find("MarkerSet")
        mpath = f"/{_set_name(mset, 'markerset')}"
        self.markers: dict[str, tuple[ET.Element, _Frame]] = {}
        uses: dict[str, int] = {}  # frame path -> how many sockets the reader follows name it
        tracked: set[int] = set()

        def use(owner: str, sock: ET.Element | None) -> _Frame | None:
            if sock is None:
                return None
            tracked.add(id(sock))
            f = frames.lookup(owner, sock.text or "")
            if f is not None:
                uses[f.path] = uses.get(f.path, 0) + 1
            return f

        for jel, jpath in self.joints.values():
            use(jpath, _socket(jel, "parent"))
            use(jpath, _socket(jel, "child"))
        for mk in _set_objects(mset):
            if mk.tag == "Marker":
                f = use(f"{mpath}/{mk.get('name', '')}", _socket(mk, "marker"))
                if f is not None:
                    self.markers[mk.get("name", "")] = (mk, f)
        for path, el in frames.elements.items():
            use(path, _socket(el, "frame"))
        self.uses = uses
        # any other socket (forces, geometry, ...): absolute paths as they are, relative ones by their last name
        self.other_refs = {(el.text or "").strip() for el in mel.iter()
                           if el.tag.startswith(("socket_", "connector_")) and id(el) not in tracked}
        self.other_refs.discard("")

    def used_elsewhere(self, path: str) -> bool:
        """Whether the offset frame at ``path`` is used by more than the one joint that is being edited."""
        if self.uses.get(path, 0) > 1:
            return True
        name = path.rsplit("/", 1)[-1]
        for ref in self.other_refs:
            if (_normpath("/", ref) == path) if ref.startswith("/") else (ref.rstrip("/").rsplit("/", 1)[-1] == name):
                return True
        return False

    def parent_pose(self, frame: _Frame) -> tuple[str, OsimOffset]:
        """The pose, in its base body, of the frame an offset frame is attached to."""
        assert frame.parent is not None
        parent = self.frames.frames[frame.parent]
        return self.frames.resolve(parent)


# ----------------------------------------------------------------------------------------------------------
# the writer
# ----------------------------------------------------------------------------------------------------------


def _estimates(result, frame: int) -> tuple[int, dict[str, float]]:
    names = tuple(result.output.layout.params.names)
    n = len(result.time)
    if not isinstance(frame, (int, np.integer)) or isinstance(frame, bool):
        raise TypeError(f"frame must be an integer, got {frame!r}")
    if not -n <= frame < n:
        raise IndexError(f"frame {frame} is outside the result's {n} frames")
    k = int(frame) % n
    return k, {name: float(result.value(name)[k]) for name in names}


def write_estimated_osim(result, path: str | Path, frame: int = -1) -> Path:
    """Write the ``.osim`` model of ``result`` (``result.model.source``) with the joint offsets and marker
    placements estimated at ``frame`` (an index into ``result.time``; default the last frame), to ``path``.

    ``result``: a :class:`~kinefuse.api.Result` (anything with ``.model.source``, ``.output.layout.params.names``,
    ``.value(name)`` and ``.time``) whose model was read from an OpenSim file. See the module docstring for what
    is written. Returns ``path``. Raises :class:`SpecError` when the model was not read from an ``.osim`` file,
    when the file no longer matches the model (a segment or marker it estimated is not in it), or when ``path``
    is the source file itself; ``IndexError`` for a frame outside the result.
    """
    source = Path(str(getattr(result.model, "source", "")))
    if source.suffix.lower() != ".osim":
        raise SpecError(f"{source}: the model was not read from an OpenSim .osim file; nothing to write back")
    path = Path(path)
    if path.exists() and path.resolve() == source.resolve():
        raise SpecError(f"{path}: is the model's source file; write the estimated model elsewhere")
    k, est = _estimates(result, frame)
    osim = read_osim(source)  # validates the file (one-line SpecError)
    in_file = {m.name: m.body for m in osim.markers}
    marker_set = getattr(result.model, "marker_set", None)
    from_set: set[str] = set()  # OpenSim markers the model took from a marker set file: always written
    if marker_set:
        osim = read_marker_set(marker_set, osim)
        from_set = {m.name for m in read_marker_set(marker_set, replace(osim, markers=())).markers}
    spec = osim_spec(osim)
    seg_offset = {s["name"]: np.array(s["offset"], dtype=float) for s in spec["segments"]}
    marker_pos = {s["name"]: np.array(s["position"], dtype=float) for s in spec["sensors"]}
    marker_of = {label_to_name(m.name): m for m in osim.markers if m.body != "ground"}
    joint_of = {j.child: j for j in osim.joints}

    new_offsets: dict[str, np.ndarray] = {}  # segment -> its new offset (in the parent's M frame)
    new_markers: dict[str, np.ndarray] = {}  # sensor -> its new position (in the segment's M frame)
    kinds = {getattr(s, "name", None): getattr(s, "kind", None) for s in getattr(result.model, "sensors", ())}
    for name, value in est.items():
        owner, _, rest = name.partition(".")
        if rest in ("offset.x", "offset.y", "offset.z"):
            if owner not in seg_offset:
                raise SpecError(f"{source}: the estimation has segment {owner!r}, which the file does not give "
                                "(the model does not come from this file)")
            new_offsets.setdefault(owner, seg_offset[owner].copy())[_AXES.index(rest[-1])] = value
        elif rest in ("position.x", "position.y", "position.z") and kinds.get(owner, "marker") == "marker":
            if owner not in marker_pos:
                if owner in kinds:  # a marker sensor of the model that is not one of the file's
                    raise SpecError(f"{source}: the estimation has marker {owner!r}, which the file does not "
                                    "give (the model does not come from this file)")
                continue
            new_markers.setdefault(owner, marker_pos[owner].copy())[_AXES.index(rest[-1])] = value

    # targets in body coordinates: the parent-side joint frame's origin, each marker's location
    joint_targets: dict[str, np.ndarray] = {}  # joint name -> p_PF in the parent body
    for seg, o in new_offsets.items():
        j = joint_of[seg]
        delta = o - seg_offset[seg]
        if not np.any(delta):
            continue
        R_pm = np.eye(3) if j.parent == "ground" else joint_of[j.parent].child_offset.rotation
        joint_targets[j.name] = j.parent_offset.position + R_pm @ delta
    marker_targets: dict[str, np.ndarray] = {}  # OpenSim marker name -> x_B in its body
    for m in osim.markers:
        if m.name in from_set:
            marker_targets[m.name] = m.location
    for sensor, x in new_markers.items():
        m = marker_of[sensor]
        delta = x - marker_pos[sensor]
        if not np.any(delta):
            continue
        marker_targets[m.name] = m.location + joint_of[m.body].child_offset.rotation @ delta
    # markers of the marker set the file lacks (added) or puts on another body (moved): body and location
    # and, as OpenSim's updateMarkerSet, the marker set's <fixed> flags
    merged = {m.name: m for m in osim.markers}
    placed = {name: (merged[name].body, x, merged[name].fixed) for name, x in marker_targets.items()
              if in_file.get(name) != merged[name].body or name in from_set}
    for name in placed:
        del marker_targets[name]

    doc = _Doc(source.read_bytes())
    mel = doc.root.find("Model")
    assert mel is not None  # (read_osim checked)
    r = _Reader(source)
    if _set_objects(mel.find("JointSet")) or mel.find("Ground") is not None:  # the reader's test
        _write_v4(doc, r, mel, osim, joint_targets, marker_targets, placed)
    else:
        _write_v3(doc, mel, osim, joint_targets, marker_targets, placed)
    doc.set_attribute(mel, "name", osim.name + NAME_SUFFIX)
    t = float(result.time[k])
    doc.insert_comment(f"Written by kinefuse from {source} with the segment offsets and marker placements "
                       f"estimated at frame {k} of {len(result.time)} (time {t!r} s): "
                       f"{len(joint_targets)} joint offset(s) and {len(marker_targets)} marker location(s) "
                       "changed" + (f", {len(placed)} marker(s) of the marker set {marker_set} added or moved"
                                    if placed else "") + "; everything else as in that file.")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(doc.result())
    return path


def _set_vector(doc: _Doc, el: ET.Element, tag: str, value: np.ndarray) -> None:
    sub = el.find(tag)
    if sub is None:
        doc.add_child(el, f"<{tag}>{_num(value)}</{tag}>")
    else:
        doc.set_text(sub, _num(value))


def _place_markers(doc: _Doc, mel: ET.Element, placed: dict[str, tuple[str, np.ndarray, bool]], body_ref) -> None:
    """Write each marker of ``placed`` (name -> (body, location in it, fixed), the markers of a marker set):
    a marker the file has gets that body (its frame reference replaced where it differs), location and
    ``<fixed>``; the others are appended to the MarkerSet (made when the model has none).
    ``body_ref(marker element or None, body)`` gives the (tag, text) naming the body."""
    if not placed:
        return
    mset = mel.find("MarkerSet")
    existing = {mk.get("name", ""): mk for mk in _set_objects(mset) if mk.tag == "Marker"}
    new = []
    for name, (body, x, fixed) in placed.items():
        mk = existing.get(name)
        tag, text = body_ref(mk, body)
        flag = "true" if fixed else "false"
        if mk is None:
            new.append(f"<Marker name={quoteattr(name)}><{tag}>{escape(text)}</{tag}><location>{_num(x)}"
                       f"</location><fixed>{flag}</fixed></Marker>")
            continue
        adds = []  # (one add_child per element)
        sock, loc, el = mk.find(tag), mk.find("location"), mk.find("fixed")
        if sock is None:
            adds.append(f"<{tag}>{escape(text)}</{tag}>")
        elif (sock.text or "").strip() != text:
            doc.set_text(sock, text)
        if loc is None:
            adds.append(f"<location>{_num(x)}</location>")
        else:
            doc.set_text(loc, _num(x))
        if el is None:
            adds.append(f"<fixed>{flag}</fixed>")
        elif (el.text or "").strip().lower() not in ((flag, "1") if fixed else (flag, "0")):
            doc.set_text(el, flag)
        if adds:
            doc.add_child(mk, adds)
    if not new:
        return
    if mset is None:
        doc.add_child(mel, f"<MarkerSet name=\"markerset\"><objects>{''.join(new)}</objects><groups /></MarkerSet>")
    elif mset.find("objects") is None:
        doc.add_child(mset, f"<objects>{''.join(new)}</objects>")
    else:
        doc.add_child(mset.find("objects"), new)


def _write_v3(doc: _Doc, mel: ET.Element, osim: OsimModel, joint_targets: dict[str, np.ndarray],
              marker_targets: dict[str, np.ndarray], placed: dict[str, tuple[str, np.ndarray, bool]]) -> None:
    for b in _set_objects(mel.find("BodySet")):
        holder = b.find("Joint")
        for jel in _children(holder if holder is not None else b.find("joint")):
            p = joint_targets.get(jel.get("name", ""))
            if p is not None:
                _set_vector(doc, jel, "location_in_parent", p)
    for mk in _set_objects(mel.find("MarkerSet")):
        x = marker_targets.get(mk.get("name", "")) if mk.tag == "Marker" else None
        if x is not None:
            _set_vector(doc, mk, "location", x)
    _place_markers(doc, mel, placed, lambda mk, body: ("body", body))


def _write_v4(doc: _Doc, r: _Reader, mel: ET.Element, osim: OsimModel, joint_targets: dict[str, np.ndarray],
              marker_targets: dict[str, np.ndarray], placed: dict[str, tuple[str, np.ndarray, bool]]) -> None:
    m = _V4(r, mel)
    for jname, p_pf in joint_targets.items():
        jel, jpath = m.joints[jname]
        sock = _socket(jel, "parent")
        assert sock is not None
        frame = m.frames.lookup(jpath, sock.text or "")
        assert frame is not None
        el = m.frames.elements.get(frame.path) if frame.body is None else None
        if el is not None and not m.used_elsewhere(frame.path):
            _, X_bq = m.parent_pose(frame)  # the frame the offset frame sits on, in the body
            local = X_bq.rotation.T @ (p_pf - X_bq.position) if not X_bq.is_identity else p_pf
            _set_vector(doc, el, "translation", local)
            continue
        # the body itself, or a frame others use too: a new offset frame owned by the joint
        body, X_bf = m.frames.resolve(frame)
        if el is not None and m.frames.frames[frame.parent].body is not None and el.find("orientation") is not None:
            orientation = " ".join((el.findtext("orientation") or "0 0 0").split())  # as the file has it
        else:
            orientation = _num(X_bf.orientation)
        holder = jel.find("frames")
        taken = {f.get("name", "") for f in _children(holder)}
        base = f"{body}_offset"
        name, i = base, 1
        while name in taken or f"{jpath}/{name}" in m.frames.frames:
            name, i = f"{base}{NAME_SUFFIX}{'' if i == 1 else i}", i + 1
        pof = (f"<PhysicalOffsetFrame name={quoteattr(name)}><socket_parent>{escape(m.body_path[body])}"
               f"</socket_parent><translation>{_num(p_pf)}</translation><orientation>{orientation}</orientation>"
               "</PhysicalOffsetFrame>")
        if holder is None:
            doc.add_child(jel, f"<frames>{pof}</frames>")
        else:
            doc.add_child(holder, pof)
        doc.set_text(sock, name)
    for mname, x_b in marker_targets.items():
        mk, frame = m.markers[mname]
        _, X_bq = m.frames.resolve(frame)
        loc = x_b if X_bq.is_identity else X_bq.rotation.T @ (x_b - X_bq.position)
        _set_vector(doc, mk, "location", loc)
    _place_markers(doc, mel, placed, lambda mk, body: (
        getattr(_socket(mk, "marker") if mk is not None else None, "tag", "socket_parent_frame"), m.body_path[body]))
