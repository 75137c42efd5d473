"""TRC marker files (kinefuse.io.trc) and marker-file binding, as a user meets them.

The real files are the shared data's TRCs (../shared/data; skipped with a reason when absent): each is read, its
header agrees with the data, and cells equal those of an independent parse of the text written in this file.
Synthetic TRCs written here test units, missing cells, short rows, labels with dots or subject prefixes, the lab
frame, every rejection (one line naming the file and line) and, end to end through ``kinefuse estimate``, the
marker-file rules of binding: unknown labels are listed and ignored, model markers the file lacks are listed and
have no readings, a file whose labels match nothing is refused.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinefuse.io.bind import bind, read_recording
from kinefuse.io.markers import label_to_name, lab_rotation
from kinefuse.io.trc import read_trc
from kinefuse.model.spec import SpecError
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
_ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def shared(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data not available: {path} (the real recordings live in ../shared/data)")
    return path


def _independent_cells(path: Path) -> tuple[list[str], list[list[str]]]:
    """Labels and data rows of a TRC by plain string splitting (the test's own parse, not the reader's)."""
    lines = path.read_text().splitlines()
    labels = [c.strip() for c in lines[3].split("\t")[2:] if c.strip()]
    rows = [ln.split("\t") for ln in lines[5:] if ln.strip()]
    return labels, rows


def write_trc(path: Path, labels: list[str], time: np.ndarray, xyz: np.ndarray, units: str = "mm",
              rate: float = 100.0, blank_missing: bool = True) -> Path:
    """A TRC as OpenSim writes it; NaN coordinates become empty cells."""
    T, M = len(time), len(labels)
    head = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:.2f}\t{rate:.2f}\t{T}\t{M}\t{units}\t{rate:.2f}\t1\t{T}",
        "Frame#\tTime\t" + "\t\t\t".join(labels) + "\t\t",
        "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(M) for a in "XYZ"),
        "",
    ]
    body = []
    for k in range(T):
        cells = [str(k + 1), f"{time[k]:.6f}"]
        for m in range(M):
            cells += ["" if (blank_missing and np.isnan(v)) else f"{v:.6f}" for v in xyz[k, m]]
        body.append("\t".join(cells))
    path.write_text("\n".join(head + body) + "\n")
    return path


# ---------------------------------------------------------------------------------------------- real files


@pytest.mark.parametrize("name", ["gait2354_walk/subject01_walk1.trc", "gait2354_walk/subject01_static.trc",
                                  "rajagopal_walk/markers_walk.trc", "rajagopal_walk/static_walk_1.trc",
                                  "arm26_smoke/arm26_elbow_flex.trc", "missing_markers_c3d/std_walking2_markers.trc"])
def test_shared_trc_files_agree_with_their_header_and_text(name):
    path = shared(*name.split("/"))
    rec, info = read_trc(path)
    labels, rows = _independent_cells(path)
    assert info.units == "mm"
    assert info.labels == tuple(labels)
    assert int(float(info.header["NumFrames"])) == rec.nframes == len(rows)
    assert rec.values.shape == (len(rows), 3 * len(labels))
    assert rec.columns[:3] == tuple(f"{label_to_name(labels[0])}.{c}" for c in "xyz")
    assert np.all(np.diff(rec.time) > 0)
    # the time column rules: std_walking2_markers.trc (OpenSim's "ds_" file) keeps every 10th frame of the
    # 250 Hz trial but still says DataRate 250
    step = 10.0 / info.rate if "ds_" in path.read_text()[:200] else 1.0 / info.rate
    assert np.isclose(np.median(np.diff(rec.time)), step, rtol=0.05)
    # every cell equals the text (mm -> m); an empty cell is missing
    for k in (0, len(rows) // 2, len(rows) - 1):
        cells = rows[k][2:2 + 3 * len(labels)]
        cells += [""] * (3 * len(labels) - len(cells))
        want = np.array([float(c) / 1000 if c.strip() else np.nan for c in cells])
        np.testing.assert_array_equal(np.isnan(rec.values[k]), np.isnan(want))
        np.testing.assert_allclose(rec.values[k][~np.isnan(want)], want[~np.isnan(want)], rtol=0, atol=1e-12)
        assert rec.time[k] == pytest.approx(float(rows[k][1]), abs=1e-12)


def test_gait2354_walk_has_the_documented_shape():
    rec, info = read_trc(shared("gait2354_walk", "subject01_walk1.trc"))
    assert (rec.nframes, len(info.labels), info.rate) == (151, 41, 60.0)
    assert "R_ASIS" in rec.sensor_names() and "R.ASIS" in info.labels
    assert not np.isnan(rec.values).any()  # the README: no gaps
    # a pelvis marker is about a metre above the floor in OpenSim's Y-up lab
    assert 0.8 < np.nanmean(rec.values[:, rec.column_index("R_ASIS.y")]) < 1.2


def test_std_walking2_missing_markers_are_whole_and_about_half():
    rec, info = read_trc(shared("missing_markers_c3d", "std_walking2_markers.trc"))
    xyz = rec.values.reshape(rec.nframes, -1, 3)
    nan = np.isnan(xyz)
    assert np.array_equal(nan.any(axis=2), nan.all(axis=2))  # a marker is missing with all its coordinates
    assert 0.4 < nan.all(axis=2).mean() < 0.6


# ----------------------------------------------------------------------------------------- synthetic files


def test_units_missing_cells_short_rows_labels_and_lab_axes(tmp_path):
    rng = np.random.default_rng(0)
    time = np.arange(5) / 100.0
    xyz = rng.normal(size=(5, 3, 3))
    xyz[2, 1] = np.nan
    labels = ["R.ASIS", "Bob:LASI", "toe marker"]
    for units, scale in (("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)):
        rec, _ = read_trc(write_trc(tmp_path / f"u_{units}.trc", labels, time, xyz, units))
        assert rec.sensor_names() == ("R_ASIS", "LASI", "toe_marker")
        got = rec.values.reshape(5, 3, 3)
        present = ~np.isnan(xyz)  # printed to 6 decimals
        np.testing.assert_allclose(got[present], scale * xyz[present], rtol=0, atol=0.6e-6 * scale)
        assert np.isnan(got[2, 1]).all() and not np.isnan(got[2, [0, 2]]).any()
        assert rec.ignorable == frozenset(rec.columns)
    # a row that stops early: its last markers are missing
    path = write_trc(tmp_path / "short.trc", labels, time, xyz, "m")
    lines = path.read_text().splitlines()
    lines[6] = "\t".join(lines[6].split("\t")[:5])  # frame 1: time and the first marker only
    path.write_text("\n".join(lines) + "\n")
    rec, _ = read_trc(path)
    assert not np.isnan(rec.values[0, :3]).any() and np.isnan(rec.values[0, 3:]).all()
    # lab axes: a Z-up lab into a Y-up model frame
    R = lab_rotation(("x", "z", "-y"))
    rec, _ = read_trc(write_trc(tmp_path / "lab.trc", labels, time, xyz, "m"), lab_axes=("x", "z", "-y"))
    got = rec.values.reshape(5, 3, 3)
    np.testing.assert_allclose(got[0, 0], [xyz[0, 0, 0], xyz[0, 0, 2], -xyz[0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(R @ np.array([0.0, 0.0, 1.0]), [0.0, 1.0, 0.0])  # lab up is model +y


def test_lab_axes_that_are_not_a_rotation_are_refused():
    for bad in (("x", "x", "z"), ("x", "y", "-z"), ("x", "y"), ("x", "y", "w"), "xyz"):
        with pytest.raises(SpecError, match="lab_axes"):
            lab_rotation(bad)


def _good(tmp_path: Path) -> Path:
    return write_trc(tmp_path / "good.trc", ["A", "B"], np.arange(3) / 100.0, np.ones((3, 2, 3)))


@pytest.mark.parametrize("edit, match", [
    (lambda t: "", "empty file"),
    (lambda t: "time,A.x\n0,1\n", "line 1: not a TRC file"),
    (lambda t: "\n".join(t.splitlines()[:3]), "truncated header"),
    (lambda t: t.replace("\tmm\t", "\tfurlongs\t"), "line 3: Units: unknown length unit 'furlongs'"),
    (lambda t: t.replace("Frame#\tTime\tA", "Frame#\tTime\tA\t\t\tC"), "line 4: 3 marker labels, but NumMarkers is 2"),
    (lambda t: t.replace("\n2\t0.010000\t1.000000", "\n2\t0.010000\tabc"),
     r"line 8, column 3 \(A.x\): not a number: 'abc'"),
    (lambda t: t.replace("\n3\t0.020000\t", "\n3\t0.005000\t"), "line 9: time 0.005 does not increase"),
    (lambda t: t.replace("\n2\t0.010000\t", "\n2\t\t"), "line 8: the time cell is empty"),
    (lambda t: t.rstrip("\n") + "\t1\t2\n", "line 9: 10 cells, expected at most 8"),
    (lambda t: "\n".join(t.splitlines()[:6]) + "\n", "no data rows"),
])
def test_bad_trc_files_get_one_line_naming_file_and_line(tmp_path, edit, match):
    path = _good(tmp_path)
    path.write_text(edit(path.read_text()))
    with pytest.raises(SpecError, match=match) as e:
        read_trc(path)
    msg = str(e.value)
    assert msg.startswith(str(path)) and "\n" not in msg


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(SpecError, match="no such file"):
        read_trc(tmp_path / "nope.trc")
    (tmp_path / "x.xyz").write_text("1")
    with pytest.raises(SpecError, match=r"unsupported recording format '.xyz'"):
        read_recording(tmp_path / "x.xyz")


# ------------------------------------------------------------------------------------ binding, end to end


@pytest.fixture(scope="module")
def fullbody_trial(tmp_path_factory):
    """2 s of simulated fullbody markers written as a lab would: a TRC in mm with an extra label, one model
    marker absent, some empty cells."""
    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=2.0, rate=60.0, seed=3, miscalibrate=False))
    names = [s.name for s in model.sensors]
    xyz = np.stack([sim.recording.select(n, ("x", "y", "z")) for n in names], axis=1)
    keep = [i for i, n in enumerate(names) if n != "LFIN"]
    labels = [names[i] for i in keep] + ["EXTRA"]
    data = np.concatenate([xyz[:, keep], np.full((len(sim.time), 1, 3), 0.3)], axis=1) * 1000.0
    data[10:20, 0] = np.nan
    path = write_trc(tmp_path_factory.mktemp("trc") / "trial.trc", labels, sim.time, data, "mm", 60.0)
    return model, sim, path


def test_marker_file_binding_ignores_unknown_labels_and_reports_absent_markers(fullbody_trial):
    model, sim, path = fullbody_trial
    rec = read_recording(path)
    notes: list[str] = []
    readings = bind(model, rec, notes)
    assert len(notes) == 2
    assert "1 marker(s) match no sensor of fullbody and are ignored: EXTRA" in notes[0]
    assert "1 marker sensor(s) of fullbody are not in the marker file(s) and have no readings: LFIN" in notes[1]
    names = [s.name for s in model.sensors]
    assert np.isnan(readings[names.index("LFIN")]).all()
    first = names.index(rec.sensor_names()[0])
    assert np.isnan(readings[first][10:20]).all()
    np.testing.assert_allclose(readings[names.index("RFIN")], sim.recording.select("RFIN", ("x", "y", "z")), atol=1e-9)


def test_kinefuse_estimate_reads_a_trc(fullbody_trial, tmp_path):
    model, sim, path = fullbody_trial
    proc = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "fullbody", str(path), "--out",
                           str(tmp_path / "est")], capture_output=True, text=True, env=_ENV, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "EXTRA" in proc.stderr and "LFIN" in proc.stderr and "Traceback" not in proc.stderr
    summary = json.loads((tmp_path / "est" / "summary.json").read_text())
    assert any("ignored: EXTRA" in w for w in summary["warnings"])
    assert summary["frames"] == len(sim.time)
    assert summary["marker_rms"] < 0.01  # 5 mm noise: the markers are fitted
    assert summary["residual_rms"]["LFIN"] is None  # no readings, no residual


def test_a_trc_whose_labels_match_nothing_is_refused(tmp_path):
    path = write_trc(tmp_path / "other.trc", ["Q1", "Q2"], np.arange(3) / 60.0, np.ones((3, 2, 3)))
    proc = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "fullbody", str(path), "--out",
                           str(tmp_path / "est")], capture_output=True, text=True, env=_ENV, timeout=300)
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert err.count("\n") == 0 and str(path) in err
    assert "none of its 2 marker labels (Q1, Q2) is a marker of fullbody" in err
