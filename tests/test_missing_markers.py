"""Gaps: OpenSim's walking2.c3d, a real gait trial in which about half of the marker-frames are missing (the
subject walks into and out of the capture volume), estimated end to end with docs/models/walking_c3d.toml and
the default filter.

The filter runs to the end on it (every frame has finite estimates, no divergence or re-initialisation), the
markers fit to a few millimetres, and the error bars grow where markers are missing: for every segment, the
mean posterior std of its coordinates is clearly larger over the frames in which most of its markers are
missing than over the frames in which all of them are present.

Measured (1249 frames, about 6 s for the estimate on the 2-core test machine): 50.2 % of the file's
marker-frames missing (44 points; 44.2 % of the model's 26 markers), marker RMS 3.2 mm per component (the
largest per-marker RMS is 5.4 mm, LTB1), and std ratios of 4.0 (pelvis) to about 220 (shanks and feet) between
the frames where the segment's markers are mostly missing and where all are present. (Before the frames
preceding the calibration weighed the placements' prior uncertainty, frames 0-346 here: 2.8 mm, 4.8 mm RTB1, and
ratios 2.8 to 200.) The bounds below leave room for that.

Skips when the shared data (../shared/data/missing_markers_c3d) or ezc3d is not available.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ezc3d", reason="reading C3D files needs ezc3d (pip install 'kinefuse[c3d]')")

from kinefuse import api
from kinefuse.io.c3d import read_c3d

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TRIAL = DATA / "missing_markers_c3d" / "walking2.c3d"
MODEL = Path(__file__).resolve().parents[1] / "docs" / "models" / "walking_c3d.toml"

#: The model's markers, by segment (docs/models/walking_c3d.toml).
SEGMENT_MARKERS = {
    "pelvis": ("LASI", "RASI", "LPSI", "RPSI"),
    "trunk": ("C7", "T10", "CLAV", "STRN"),
    "thigh_r": ("RTH1", "RTH2", "RTH3"),
    "shank_r": ("RTB1", "RTB2", "RTB3"),
    "foot_r": ("RCAL", "RMT1", "RMT2"),
    "thigh_l": ("LTH1", "LTH2", "LTH3"),
    "shank_l": ("LTB1", "LTB2", "LTB3"),
    "foot_l": ("LCAL", "LMT1", "LMT2"),
}

#: Bounds, from the measurements in the module docstring.
MARKER_RMS_MAX = 0.006  # m, per component over all marker readings (measured 2.8 mm)
SENSOR_RMS_MAX = 0.010  # m, per marker (measured at most 4.8 mm)
STD_RATIO_MIN = 1.5  # mostly-missing over all-present mean coordinate std (measured 2.8 at the least)


@pytest.fixture(scope="module")
def trial():
    if not TRIAL.is_file():
        pytest.skip(f"shared test data not available: {TRIAL}")
    rec, info = read_c3d(TRIAL)
    return rec, info


@pytest.fixture(scope="module")
def result(trial):
    return api.estimate(MODEL, TRIAL)


def present(rec, name: str) -> np.ndarray:
    """Frames in which the marker ``name`` has a reading (all three coordinates)."""
    idx = [rec.columns.index(f"{name}.{c}") for c in "xyz"]
    return np.all(np.isfinite(rec.values[:, idx]), axis=1)


def test_the_file_is_gappy(trial):
    rec, info = trial
    assert len(info.labels) == 44 and info.rate == 250.0 and rec.nframes == 1249
    seen = np.stack([present(rec, name) for name in dict.fromkeys(c.rsplit(".", 1)[0] for c in rec.columns)], 1)
    missing = 1.0 - seen.mean()
    assert 0.40 <= missing <= 0.55, f"{missing:.1%} of the marker-frames are missing"
    # the model's own markers are as gappy, and no frame has all of them before frame 400
    ours = np.stack([present(rec, m) for ms in SEGMENT_MARKERS.values() for m in ms], 1)
    assert 0.40 <= 1.0 - ours.mean() <= 0.55
    assert not ours[:400].all(axis=1).any()


def test_runs_to_the_end_without_divergence(trial, result):
    rec, _ = trial
    out = result.output
    assert len(result.time) == rec.nframes
    assert np.all(np.isfinite(out.mean)), "non-finite estimates"
    assert np.all(np.isfinite(out.std)) and np.all(out.std >= 0), "non-finite or negative stds"
    s = result.summary
    assert s["frames"] == rec.nframes
    assert s["events"] == [], f"divergence / re-initialisation / misfit events: {s['events']}"
    bad = [w for w in s["warnings"] if any(k in w for k in ("divergence", "re-initialis", "does not fit"))]
    assert not bad, bad
    assert s["started_frame"] >= 0, "the calibration never started"


def test_markers_fit(result):
    s = result.summary
    assert s["marker_rms"] < MARKER_RMS_MAX, f"marker RMS {s['marker_rms'] * 1000:.2f} mm"
    worst = {k: v for k, v in s["residual_rms"].items() if v is not None and v >= SENSOR_RMS_MAX}
    assert not worst, f"marker RMS above {SENSOR_RMS_MAX * 1000:.0f} mm: {worst}"


def test_error_bars_grow_where_markers_are_missing(trial, result):
    rec, _ = trial
    body = result.model.body
    seen = {m: present(rec, m) for ms in SEGMENT_MARKERS.values() for m in ms}
    anything = np.any(np.stack(list(seen.values()), 1), axis=1)
    first, last = np.flatnonzero(anything)[[0, -1]]
    span = np.zeros(rec.nframes, bool)  # from the first to the last frame with any marker: the gaps in between
    span[first:last + 1] = True
    ratios = {}
    for seg, markers in SEGMENT_MARKERS.items():
        count = np.sum([seen[m] for m in markers], axis=0)
        coords = [c for c in body.coord_names if c.split(".", 1)[0] == seg]
        if seg == "pelvis":  # its rotations (its translations are fixed by any marker of the body)
            coords = [c for c in coords if c.rsplit(".", 1)[1] in ("rx", "ry", "rz")]
        std = np.mean([result.std(c) for c in coords], axis=0)
        full = span & (count == len(markers))
        mostly_missing = span & (count <= len(markers) // 2)
        assert full.sum() >= 100 and mostly_missing.sum() >= 100, seg
        ratios[seg] = std[mostly_missing].mean() / std[full].mean()
    low = {k: round(v, 2) for k, v in ratios.items() if not v > STD_RATIO_MIN}
    assert not low, f"coordinate std (mostly missing / all present) not above {STD_RATIO_MIN}: {low}"


def test_with_the_default_outlier_gate_it_runs_to_the_end_too(trial, tmp_path):
    """The gate's predicted covariance includes the placement priors before the calibration starts (frame
    347 here) and the combinations held at their prior; without them it rejected the thigh markers from their
    first appearance until a divergence at frame 256. The model turns the gate off; with it on, nothing
    diverges either. Measured: 1 reading rejected, marker RMS 3.2 mm. Before the update weighed the
    placements' prior uncertainty too (in frames 225-263 only two to five thigh markers are seen, and each frame
    moved the state by 10-19 prior stds to fit them to their 5 mm noise): 98 rejected and 4.0 mm, and with the
    Levenberg-Marquardt iterations run to convergence, a divergence at frame 263."""
    cfg = tmp_path / "gate.toml"
    cfg.write_text("[estimation]\noutlier_probability = 1e-6\n")
    res = api.estimate(MODEL, TRIAL, config=cfg)
    assert res.summary["events"] == []
    assert np.all(np.isfinite(res.output.mean))
    assert res.summary["marker_rms"] < MARKER_RMS_MAX
    used = sum(res.output.residual_count[m] for ms in SEGMENT_MARKERS.values() for m in ms) / 3  # readings
    assert sum(res.summary["rejected"].values()) < 0.001 * used  # measured: 1 of about 18 000 (98 before)
