"""Helpers shared by the .osim tests: pieces of OpenSim 4 XML for synthetic models, and a Vec3 reader."""

from __future__ import annotations

import numpy as np


def vec(v) -> str:
    """A vector as OpenSim writes it (space-separated, full precision)."""
    return " ".join(repr(float(x)) for x in v)


def coord(name: str, default: float = 0.0, rng=(-1.5, 1.5), locked: bool = False) -> str:
    return (f'<Coordinate name="{name}"><default_value>{default}</default_value><range>{rng[0]} {rng[1]}</range>'
            f"<clamped>false</clamped><locked>{str(locked).lower()}</locked></Coordinate>")


def pof(name: str, parent: str, t, o) -> str:
    """A PhysicalOffsetFrame on ``parent`` at translation ``t``, orientation ``o`` (body-fixed XYZ)."""
    return (f'<PhysicalOffsetFrame name="{name}"><socket_parent>{parent}</socket_parent>'
            f"<translation>{vec(t)}</translation><orientation>{vec(o)}</orientation></PhysicalOffsetFrame>")


def joint(tag: str, name: str, parent: str, child: str, coords: list[str], r, extra: str = "",
          parent_path: str | None = None) -> str:
    """A joint owning its two offset frames (``<name>_p`` on the parent, ``<name>_c`` on the child), placed by
    the draws ``r(0.2)``, ``r()`` (parent side) and ``r(0.1)``, ``r()`` (child side), in that order."""
    pp = parent_path or ("/ground" if parent == "ground" else f"/bodyset/{parent}")
    frames = pof(f"{name}_p", pp, r(0.2), r()) + pof(f"{name}_c", f"/bodyset/{child}", r(0.1), r())
    return (f'<{tag} name="{name}"><socket_parent_frame>{name}_p</socket_parent_frame>'
            f"<socket_child_frame>{name}_c</socket_child_frame><coordinates>{''.join(coords)}</coordinates>"
            f"<frames>{frames}</frames>{extra}</{tag}>")


def vec3(v) -> np.ndarray:
    """An OpenSim Vec3 (from the bindings) as a numpy array."""
    return np.array([v.get(k) for k in range(3)])


#: The shared data folder and the OpenSim models in it (../shared/data; tests skip when it is absent).
DATA = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "data"
MODELS = {
    "gait2354": "gait2354_walk/gait2354_simbody.osim",
    "gait2354_subject01": "gait2354_walk/subject01_simbody.osim",
    "gait10dof": "gait10dof_walk/gait10dof18musc.osim",
    "gait10dof_subject01": "gait10dof_walk/subject01.osim",
    "rajagopal_walk": "rajagopal_walk/subject_walk_scaled.osim",
    "arm26": "arm26_smoke/arm26.osim",
    "rajagopal_opensense": "opensense_imu/Rajagopal2015_opensense.osim",
}


def data(rel: str):
    """The shared data file ``rel`` (a Path), or a skip when the shared data folder does not have it."""
    import pytest

    path = DATA / rel
    if not path.exists():
        pytest.skip(f"shared data file {path} not available (the shared data folder is absent)")
    return path


def opensim_module():
    """The OpenSim bindings (logging errors only), or a skip without them."""
    import pytest

    opensim = pytest.importorskip("opensim", reason="OpenSim Python bindings not installed (oracle test)")
    opensim.Logger.setLevelString("error")
    return opensim


def estimated_geometry(result, frame: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The offsets ``(S, 3)`` and each sensor's parameters at ``frame`` of a kinefuse Result: the estimate where
    estimated, else the model's prior."""
    model = result.model  # (what write_estimated_osim reads of a Result, so that stand-ins work too)
    names = set(result.output.layout.params.names)
    offsets = np.array(model.body.offsets, dtype=float)
    for i, seg in enumerate(model.body.segment_names):
        for c, ax in enumerate("xyz"):
            if f"{seg}.offset.{ax}" in names:
                offsets[i, c] = result.value(f"{seg}.offset.{ax}")[frame]
    params = {}
    for s in model.sensors:
        p = np.array(s.mean, dtype=float)
        for c, pn in enumerate(s.qualified_param_names()):
            if pn in names:
                p[c] = result.value(pn)[frame]
        params[s.name] = p
    return offsets, params


def trc_subset(src, dst, frames: int):
    """The first ``frames`` frames of the TRC file ``src`` written to ``dst`` (NumFrames and OrigNumFrames set
    to ``frames``), for short runs; returns ``dst``."""
    lines = src.read_text().splitlines()
    head, rows = lines[:5], [r for r in lines[5:] if r.strip()][:frames]
    cells = head[2].split("\t")
    cells[2] = cells[7] = str(frames)  # NumFrames, OrigNumFrames
    head[2] = "\t".join(cells)
    dst.write_text("\n".join(head + rows) + "\n")
    return dst

