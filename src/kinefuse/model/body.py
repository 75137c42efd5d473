"""The immutable body model: a kinematic tree of segments, built once, passed to every algorithm.

Topology (parent indices, joint types, coordinate slices, ancestor masks) is fixed at build time; numbers
are read-only arrays. Segment ``k`` with parent ``l`` (FORMATS.md):
``R_k = R_l · exp(frame_k) · J_k(θ_k)``, ``p_k = p_l + R_l · offset_k`` (free joints add ``R_l · t``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import rotations as rot
from .joints import Joint


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Segment:
    """One rigid segment and the joint that connects it to its parent (``parent == -1``: the world)."""

    name: str
    parent: int
    joint: Joint
    offset: np.ndarray  # (3,) joint centre in the parent frame, prior mean (m)
    offset_std: np.ndarray  # (3,) prior std; 0 = known exactly
    frame: np.ndarray  # (3,) fixed rotation vector of the joint frame in the parent frame
    initial: np.ndarray  # (ncoords,) prior mean of the coordinates at the first frame
    initial_std: np.ndarray  # (ncoords,)
    jerk_std: float | None = None  # per-segment override of the white-jerk intensity
    range: np.ndarray | None = None  # (ncoords, 2) plausible range of each coordinate (simulation)
    # kinefuse extension: prior std of a common relative size change of the segment (its children's joint
    # offsets and its sensors' positions scale together; 0 = none; see estimation.layout.build_params)
    scale_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("offset", "offset_std", "frame", "initial", "initial_std"):
            object.__setattr__(self, name, _ro(getattr(self, name)))
        if self.range is not None:
            object.__setattr__(self, "range", _ro(self.range))


@dataclass(frozen=True, eq=False)
class Body:
    """A kinematic tree. Segments are listed parents first."""

    name: str
    segments: tuple[Segment, ...]
    gravity: np.ndarray = field(default_factory=lambda: _ro([0.0, 0.0, -9.81]))
    magnetic_field: np.ndarray | None = None
    # derived at build time
    coord_names: tuple[str, ...] = field(init=False)
    coord_start: tuple[int, ...] = field(init=False)  # first coordinate index of each segment
    coord_segment: np.ndarray = field(init=False)  # (n,) segment owning each coordinate
    coord_translational: np.ndarray = field(init=False)  # (n,) bool
    chain_coords: np.ndarray = field(init=False)  # (S, n) bool: coordinate moves segment
    chain_segments: np.ndarray = field(init=False)  # (S, S) bool: [k, m] m is k or an ancestor of k
    parent_index: np.ndarray = field(init=False)  # (S,) each segment's parent, -1 for the roots
    frame_R: np.ndarray = field(init=False)  # (S, 3, 3) exp(frame)
    up: np.ndarray = field(init=False)  # (3,) unit vertical, opposite to gravity (Z when gravity is 0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "gravity", _ro(self.gravity))
        if self.magnetic_field is not None:
            object.__setattr__(self, "magnetic_field", _ro(self.magnetic_field))
        names, starts, owner, trans = [], [], [], []
        for k, seg in enumerate(self.segments):
            if not -1 <= seg.parent < k:
                raise ValueError(f"segment {seg.name!r}: parent must be listed before it")
            starts.append(len(names))
            names += [f"{seg.name}.{c}" for c in seg.joint.coords]
            owner += [k] * seg.joint.ncoords
            trans += list(seg.joint.translational)
        S, n = len(self.segments), len(names)
        chain_seg = np.zeros((S, S), bool)
        for k, seg in enumerate(self.segments):
            if seg.parent >= 0:
                chain_seg[k] = chain_seg[seg.parent]
            chain_seg[k, k] = True
        owner_arr = np.array(owner, dtype=int)
        chain_coords = chain_seg[:, owner_arr] if n else np.zeros((S, 0), bool)
        g = np.asarray(self.gravity)
        up = -g / np.linalg.norm(g) if np.linalg.norm(g) > 0 else np.array([0.0, 0.0, 1.0])
        for name, value in (
            ("coord_names", tuple(names)),
            ("coord_start", tuple(starts)),
            ("coord_segment", _ro(owner_arr).astype(int)),
            ("coord_translational", np.array(trans, dtype=bool)),
            ("chain_coords", chain_coords),
            ("chain_segments", chain_seg),
            ("parent_index", np.array([seg.parent for seg in self.segments], dtype=np.intp)),
            ("frame_R", _ro(rot.exp(np.array([s.frame for s in self.segments]).reshape(S, 3)))),
            ("up", _ro(up)),
        ):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def ncoords(self) -> int:
        return len(self.coord_names)

    @property
    def nsegments(self) -> int:
        return len(self.segments)

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    def segment_index(self, name: str) -> int:
        for k, s in enumerate(self.segments):
            if s.name == name:
                return k
        raise KeyError(f"no segment named {name!r}")

    def coord_index(self, name: str) -> int:
        """Index of a coordinate named ``<segment>.<coord>``."""
        try:
            return self.coord_names.index(name)
        except ValueError:
            raise KeyError(f"no coordinate named {name!r}") from None

    def coord_slice(self, k: int) -> slice:
        start = self.coord_start[k]
        return slice(start, start + self.segments[k].joint.ncoords)

    @property
    def offsets(self) -> np.ndarray:
        """Prior-mean joint offsets ``(S, 3)``."""
        return np.array([s.offset for s in self.segments]).reshape(-1, 3)

    @property
    def offset_stds(self) -> np.ndarray:
        return np.array([s.offset_std for s in self.segments]).reshape(-1, 3)

    @property
    def initial(self) -> np.ndarray:
        """Prior-mean coordinates at the first frame ``(n,)``."""
        return np.concatenate([s.initial for s in self.segments] + [np.zeros(0)])

    @property
    def initial_std(self) -> np.ndarray:
        return np.concatenate([s.initial_std for s in self.segments] + [np.zeros(0)])
