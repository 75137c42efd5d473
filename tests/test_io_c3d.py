"""The C3D marker reader (kinefuse.io.c3d) on the shared real files and on small files written with ezc3d."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ezc3d = pytest.importorskip("ezc3d")

from kinefuse.io.c3d import C3DInfo, read_c3d
from kinefuse.io.markers import label_to_name
from kinefuse.model.spec import SpecError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared(*parts: str) -> Path:
    """A file or folder under ../shared/data, or skip the test when it is not there."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared test data not available: {path}")
    return path


_WRITER = """
import json, sys
import numpy as np
import ezc3d
a = np.load(sys.argv[1])
o = json.loads(sys.argv[2])
c = ezc3d.c3d()
c["parameters"]["POINT"]["RATE"]["value"] = np.array([float(o["rate"])])
c["parameters"]["POINT"]["LABELS"]["value"] = list(o["labels"])
if o["units"] is not None:
    c["parameters"]["POINT"]["UNITS"]["value"] = [o["units"]]
xyz = a["xyz"]
pts = np.ones((4, xyz.shape[1], xyz.shape[0]))
pts[:3] = np.transpose(xyz, (2, 1, 0))
c["data"]["points"] = pts
if "residuals" in a:
    c["data"]["meta_points"] = {"residuals": np.transpose(a["residuals"])[None, :, :].astype(np.float64)}
c["header"]["points"]["first_frame"] = o["first_frame"] - 1  # ezc3d counts from 0
for label, context, minutes, seconds in o["events"]:
    c.add_event([minutes, seconds], context=context, label=label)
c.write(o["path"])
"""


def write_c3d(
    path: Path,
    labels: list[str],
    xyz: np.ndarray,
    *,
    rate: float = 100.0,
    units: str | None = "mm",
    residuals: np.ndarray | None = None,
    first_frame: int = 1,
    events: tuple[tuple[str, str, float, float], ...] = (),
) -> Path:
    """Write ``xyz`` ``(T, M, 3)`` (in ``units``) as a C3D with ezc3d; ``first_frame`` 1-based as in the file;
    ``events`` as ``(label, context, minutes, seconds)``.

    In a child process: ezc3d's writer and OpenSim (which other tests in the same session import) are SWIG
    modules whose std::vector wrappers collide, after which ezc3d's ``Parameter.set`` refuses its own vectors.
    kinefuse itself never imports OpenSim and only reads C3D files."""
    import json
    import subprocess
    import sys

    arrays = {"xyz": np.asarray(xyz, dtype=np.float64)}
    if residuals is not None:
        arrays["residuals"] = np.asarray(residuals, dtype=np.float64)
    npz = Path(str(path) + ".npz")
    np.savez(npz, **arrays)
    opts = {"rate": rate, "labels": list(labels), "units": units, "first_frame": first_frame,
            "events": [list(e) for e in events], "path": str(path)}
    proc = subprocess.run([sys.executable, "-c", _WRITER, str(npz), json.dumps(opts)], capture_output=True,
                          text=True, timeout=120)
    npz.unlink()
    assert proc.returncode == 0, proc.stderr
    return path


def ramp(frames: int, markers: int) -> np.ndarray:
    """Distinct, non-zero coordinates (mm) for a written file."""
    return 100.0 + np.arange(frames * markers * 3, dtype=np.float64).reshape(frames, markers, 3)


def read_trc(path: Path) -> tuple[float, int, str, list[str], np.ndarray, np.ndarray]:
    """Minimal TRC reader for the test: rate, declared frames, units, labels, time (N,), xyz (N, M, 3)."""
    lines = path.read_text().splitlines()
    keys, values = lines[1].split("\t"), lines[2].split("\t")
    meta = dict(zip(keys, values))
    labels = [s.strip() for s in lines[3].split("\t")[2:] if s.strip()]
    rows = [line.split("\t") for line in lines[5:] if line.strip()]
    width = 2 + 3 * len(labels)
    table = np.array([[float(x) if x.strip() else np.nan for x in (r + [""] * width)[:width]] for r in rows])
    return (float(meta["DataRate"]), int(meta["NumFrames"]), meta["Units"], labels, table[:, 1],
            table[:, 2:].reshape(len(rows), len(labels), 3))


# --------------------------------------------------------------------------------------------- real files


def test_walking2_matches_opensims_trc_conversion():
    folder = shared("missing_markers_c3d")
    rec, info = read_c3d(folder / "walking2.c3d")
    rate, nframes, units, trc_labels, trc_time, trc_xyz = read_trc(folder / "std_walking2_markers.trc")

    assert [label_to_name(s) for s in trc_labels] == [label_to_name(s) for s in info.labels]
    assert rec.sensor_names() == tuple(label_to_name(s) for s in trc_labels)
    assert info.rate == rate == 250.0
    assert info.first_frame == 1 and info.units == units == "mm"
    assert info.analog_rate == 2000.0

    # The stored standard is down-sampled ("ds_" in its header): every 10th frame and the last one, 126 rows
    # of the 1249 frames. Its rows are C3D frames, on the same time base: frame 1 at t = 0.
    assert rec.nframes == 1249 and nframes == len(trc_time) == 126
    frame = np.rint(trc_time * rate).astype(int)
    np.testing.assert_array_equal(frame, np.r_[np.arange(0, 1249, 10), 1248])
    np.testing.assert_allclose(rec.time[frame], trc_time, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.time, np.arange(1249) / 250.0, rtol=0, atol=1e-12)

    # Same axes (OpenSim did not rotate), same missing pattern, same positions to the TRC's precision: it was
    # written with 5 significant digits, so a coordinate (mm) is within half a unit of its 5th digit, i.e.
    # within 0.05 mm here, not 1e-6 m. Three of the 8205 values are near-ties that OpenSim rounded the other
    # way (-885.74499512 -> -885.75, 56.6814957 -> 56.682): its value differed from the file's float32 by
    # < 1e-5 mm before printing, hence the 1e-5 mm slack.
    ours = rec.values[frame].reshape(len(frame), -1, 3) * 1e3
    miss_ours, miss_theirs = np.isnan(ours).any(axis=2), np.isnan(trc_xyz).any(axis=2)
    np.testing.assert_array_equal(miss_ours, miss_theirs)
    assert 0.45 < miss_theirs.mean() < 0.55
    both = ~miss_ours
    a, b = ours[both], trc_xyz[both]
    assert a.size == 3 * 2735
    half_digit = 0.5 * 10.0 ** (np.floor(np.log10(np.abs(b))) - 4)
    err = np.abs(a - b)
    assert np.all(err <= half_digit + 1e-5)
    assert np.count_nonzero(err > half_digit) <= 3
    assert err.max() <= 0.0501  # mm


@pytest.mark.parametrize("name, frames, points", [("walking2.c3d", 1249, 44), ("walking5.c3d", 1103, 40)])
def test_walking_missing_fraction(name, frames, points):
    rec, info = read_c3d(shared("missing_markers_c3d", name))
    assert rec.values.shape == (frames, 3 * points)
    assert len(info.labels) == points
    missing = np.isnan(rec.values).reshape(frames, points, 3)
    assert np.array_equal(missing.any(axis=2), missing.all(axis=2))  # a marker is missing in all 3 columns
    assert 0.40 <= missing.any(axis=2).mean() <= 0.55
    assert np.nanmax(np.abs(rec.values)) < 10.0  # metres, not millimetres


def test_wheelchair_static():
    folder = shared("ktk_wheelchair_clusters")
    readme = (folder / "README.txt").read_text()
    assert "~70 Hz" in readme and "metres" in readme
    rec, info = read_c3d(folder / "sample_static.c3d")
    assert info.rate == pytest.approx(70.0, abs=0.5)
    assert info.units == "m" and info.analog_rate is None and info.first_frame == 1
    assert rec.values.shape == (700, 3 * 41)
    assert len(set(info.labels)) == len(info.labels) == 41
    assert len(set(rec.sensor_names())) == 41
    assert 0.1 < np.isnan(rec.values).mean() < 0.3  # README: ~20 % of marker-frames missing
    assert 0.1 < np.nanmax(np.abs(rec.values)) < 5.0
    np.testing.assert_allclose(np.diff(rec.time), 1.0 / info.rate, rtol=1e-12)


def test_shared_files_have_no_events():
    """Events are tested on written files below because none of the shared C3D files has any."""
    files = sorted(shared().glob("*/*.c3d"))
    assert files
    for f in files:
        assert read_c3d(f)[1].events == (), f


# --------------------------------------------------------------------------------------------- written files


def test_events(tmp_path):
    f = write_c3d(tmp_path / "ev.c3d", ["A", "B"], ramp(200, 2), first_frame=51,
                  events=(("Foot Strike", "Left", 0, 0.75), ("Foot Off", "Right", 0, 1.5), ("Late", "General", 1, 2.0)))
    rec, info = read_c3d(f)
    assert isinstance(info, C3DInfo)
    assert info.events == (
        {"label": "Foot Strike", "context": "Left", "time": 0.75},
        {"label": "Foot Off", "context": "Right", "time": 1.5},
        {"label": "Late", "context": "General", "time": 62.0},
    )
    # event times share the recording's time base (frame 1 at 0 s): 0.75 s is frame 76, row 25 here
    assert rec.time[0] <= info.events[0]["time"] <= rec.time[-1]
    assert rec.time[25] == pytest.approx(0.75, abs=1e-12)


def test_units_m_and_mm(tmp_path):
    xyz = ramp(5, 2)
    rec_mm, info_mm = read_c3d(write_c3d(tmp_path / "mm.c3d", ["A", "B"], xyz, units="mm"))
    rec_m, info_m = read_c3d(write_c3d(tmp_path / "m.c3d", ["A", "B"], xyz * 1e-3, units="m"))
    assert (info_mm.units, info_m.units) == ("mm", "m")
    np.testing.assert_allclose(rec_mm.values, xyz.reshape(5, -1) * 1e-3, rtol=1e-7)  # float32 in the file
    np.testing.assert_allclose(rec_m.values, rec_mm.values, rtol=1e-6)
    assert rec_mm.values.dtype == np.float64 and rec_mm.time.dtype == np.float64
    assert rec_mm.columns == ("A.x", "A.y", "A.z", "B.x", "B.y", "B.z")


def test_missing_units_mean_mm_and_unknown_units_are_rejected(tmp_path):
    xyz = ramp(3, 1)
    rec, info = read_c3d(write_c3d(tmp_path / "none.c3d", ["A"], xyz, units=None))
    assert info.units == "mm"
    np.testing.assert_allclose(rec.values, xyz.reshape(3, -1) * 1e-3, rtol=1e-7)
    bad = write_c3d(tmp_path / "furlong.c3d", ["A"], xyz, units="furlong")
    with pytest.raises(SpecError, match=r"furlong\.c3d: unknown length unit 'furlong'"):
        read_c3d(bad)


def test_missing_points(tmp_path):
    xyz = ramp(6, 3)
    residuals = np.zeros((6, 3))
    residuals[1, 0] = -1.0  # negative residual: invalid point (ezc3d already gives NaN)
    xyz[2, 1] = 0.0  # exactly 0, 0, 0: some writers' gap
    xyz[3, 2, 1] = np.inf  # a non-finite coordinate
    xyz[4, 2] = np.nan
    xyz[5, 0, 0] = 0.0  # one zero coordinate is a real position
    rec, _ = read_c3d(write_c3d(tmp_path / "gaps.c3d", ["A", "B", "C"], xyz, residuals=residuals))
    missing = np.isnan(rec.values).reshape(6, 3, 3)
    assert np.array_equal(missing.any(axis=2), missing.all(axis=2))
    expected = np.zeros((6, 3), dtype=bool)
    expected[1, 0] = expected[2, 1] = expected[3, 2] = expected[4, 2] = True
    np.testing.assert_array_equal(missing.any(axis=2), expected)
    assert rec.values[5, 0] == 0.0


def test_lab_axes(tmp_path):
    xyz = ramp(4, 2)
    f = write_c3d(tmp_path / "axes.c3d", ["A", "B"], xyz)
    lab, _ = read_c3d(f)
    model, _ = read_c3d(f, lab_axes=("x", "z", "-y"))
    a = lab.values.reshape(4, 2, 3)
    b = model.values.reshape(4, 2, 3)
    np.testing.assert_array_equal(b[..., 0], a[..., 0])
    np.testing.assert_array_equal(b[..., 1], a[..., 2])
    np.testing.assert_array_equal(b[..., 2], -a[..., 1])
    with pytest.raises(SpecError, match="not a rotation"):
        read_c3d(f, lab_axes=("x", "y", "-z"))


def test_first_frame_gives_time_offset(tmp_path):
    rec, info = read_c3d(write_c3d(tmp_path / "ff.c3d", ["A"], ramp(10, 1), rate=200.0, first_frame=101))
    assert info.first_frame == 101 and info.rate == 200.0
    np.testing.assert_allclose(rec.time, (100 + np.arange(10)) / 200.0, rtol=0, atol=1e-12)
    assert rec.time[0] == pytest.approx(0.5)


def test_labels_beyond_255_and_subject_prefix(tmp_path):
    labels = [f"Bob:M{i:03d}" for i in range(300)]
    rec, info = read_c3d(write_c3d(tmp_path / "many.c3d", labels, ramp(2, 300)))
    assert info.labels == tuple(labels)
    assert rec.sensor_names() == tuple(f"M{i:03d}" for i in range(300))
    assert rec.values.shape == (2, 900)


def test_no_points(tmp_path):
    f = write_c3d(tmp_path / "empty_points.c3d", [], np.zeros((4, 0, 3)))
    with pytest.raises(SpecError, match=r"empty_points\.c3d: no marker trajectories \(POINT:USED = 0\)"):
        read_c3d(f)


# --------------------------------------------------------------------------------------------- bad files


def _bad_files(tmp_path: Path, base: Path, tag: str) -> list[Path]:
    data = base.read_bytes()
    out = []
    for name, content in [
        (f"{tag}_cut600.c3d", data[:600]),
        (f"{tag}_cut60pct.c3d", data[: int(len(data) * 0.6)]),
        (f"{tag}_cut_end.c3d", data[:-600]),  # more than the padding to a 512-byte block: frames are lost
    ]:
        out.append(tmp_path / name)
        out[-1].write_bytes(content)
    return out


def _assert_one_line_error(path: Path, pattern: str = "not a readable C3D file") -> str:
    with pytest.raises(SpecError) as e:
        read_c3d(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg and pattern in msg, msg
    return msg


def test_truncated_written_file(tmp_path):
    base = write_c3d(tmp_path / "whole.c3d", ["A", "B", "C"], ramp(500, 3))
    for f in _bad_files(tmp_path, base, "written"):
        _assert_one_line_error(f)


@pytest.mark.parametrize("rel", ["missing_markers_c3d/walking2.c3d", "ktk_wheelchair_clusters/sample_static.c3d"])
def test_truncated_real_file(tmp_path, rel):
    base = shared(*rel.split("/"))
    msgs = [_assert_one_line_error(f) for f in _bad_files(tmp_path, base, base.stem)]
    assert "truncated" in msgs[1]  # ezc3d reads the frames that are there; the header says how many there were


def test_garbage_empty_missing_and_directory(tmp_path):
    rand = tmp_path / "random.c3d"
    rand.write_bytes(np.random.default_rng(0).bytes(20000))
    _assert_one_line_error(rand)
    empty = tmp_path / "empty.c3d"
    empty.write_bytes(b"")
    assert _assert_one_line_error(empty).endswith("(empty file)")
    _assert_one_line_error(tmp_path / "nope.c3d", "no such file")
    _assert_one_line_error(tmp_path, "is a directory")
    text = tmp_path / "text.c3d"
    text.write_text("PathFileType\t4\t(X/Y/Z)\tnot.c3d\n" * 50)
    _assert_one_line_error(text)


def test_without_ezc3d(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ezc3d", None)  # import ezc3d now raises ImportError
    f = tmp_path / "x.c3d"
    with pytest.raises(SpecError, match=r"x\.c3d: reading C3D needs ezc3d: pip install 'kinefuse\[c3d\]'"):
        read_c3d(f)


def test_estimate_from_a_c3d_in_a_rotated_lab_equals_the_csv(tmp_path):
    """A user's C3D: the fullbody markers written by a lab whose axes differ from the model's (model x = lab x,
    model y = lab z, model z = -lab y), in mm, with a gap. ``lab_axes`` undoes it: the estimate equals the one
    from the same readings as a model-frame recording, to rounding."""
    from kinefuse.api import estimate
    from kinefuse.io.recording import Recording
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=1.0, rate=60.0, seed=5, miscalibrate=False))
    names = [s.name for s in model.sensors]
    xyz = np.stack([sim.recording.select(n, ("x", "y", "z")) for n in names], axis=1)  # model frame, m
    xyz[20:30, names.index("RFIN")] = np.nan
    lab = np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1)  # lab = R^T model for R = (x, z, -y)
    resid = np.where(np.isnan(lab[..., 0]), -1.0, 0.0)
    path = write_c3d(tmp_path / "trial.c3d", names, np.nan_to_num(lab) * 1000.0, rate=60.0, residuals=resid)
    from_c3d = estimate(model, path, lab_axes=("x", "z", "-y"))
    plain = Recording(sim.time, [f"{n}.{c}" for n in names for c in "xyz"], xyz.reshape(len(sim.time), -1))
    from_csv = estimate(model, plain)
    assert from_c3d.summary["frames"] == len(sim.time)
    # C3D stores float32: positions agree to ~1e-7 m, the estimates to well below their error bars
    err = np.abs(from_c3d.output.mean - from_csv.output.mean)
    assert np.max(err / from_csv.output.std) < 1e-3
    assert from_c3d.summary["marker_rms"] == pytest.approx(from_csv.summary["marker_rms"], rel=1e-3)


#: Single-byte corruptions of walking2.c3d's parameter section on which ezc3d 1.7 itself, given the file, hangs
#: (more than 20 s) or crashes the process with a segmentation fault (measured), and the reason kinefuse gives.
CRASHERS = [
    (4765, 10, "has 10 dimensions (at most 7)"),  # ANALOG:UNITS' dimension count: ezc3d hangs
    (742, 221, "has 221 dimensions (at most 7)"),  # SUBJECTS:NAMES' dimension count: segmentation fault
    (4662, 181, "analog samples but no ANALOG:SCALE"),  # the name ANALOG:SCALE garbled: segmentation fault
    (6066, 140, "group entry at byte 6065 runs past the next entry"),  # EVENT_CONTEXT:DESCRIPTIONS' group id
    # made a group's: segmentation fault
    (2341, 128, "has group id -128"),  # POINT:DESCRIPTIONS' group id made -128: segmentation fault
]

_READ_ALL = """
import sys
from kinefuse.io.c3d import read_c3d
from kinefuse.model.spec import SpecError
for f in sys.argv[1:]:
    try:
        read_c3d(f)
        print("read")
    except SpecError as e:
        print("error", str(e).replace(chr(10), " "))
"""


def _read_in_a_subprocess(files: list[Path]) -> list[str]:
    """read_c3d on each file in one child process (so that a crash cannot take the test run with it); its
    output lines, after checking that it exited normally."""
    import subprocess

    r = subprocess.run([sys.executable, "-c", _READ_ALL, *map(str, files)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, f"the reader died (exit status {r.returncode}): {r.stderr[-500:]}"
    lines = r.stdout.splitlines()
    assert len(lines) == len(files)
    return lines


def test_parameter_sections_that_crash_ezc3d_are_rejected_first(tmp_path):
    base = shared("missing_markers_c3d", "walking2.c3d").read_bytes()
    files = []
    for at, value, _ in CRASHERS:
        data = bytearray(base)
        assert data[at] != value
        data[at] = value
        files.append(tmp_path / f"byte{at}.c3d")
        files[-1].write_bytes(bytes(data))
    for f, line, (_, _, reason) in zip(files, _read_in_a_subprocess(files), CRASHERS):
        assert line.startswith(f"error {f}: not a readable C3D file (") and reason in line, line


def test_random_corruptions_of_the_parameter_section_never_crash(tmp_path):
    """60 copies of walking2.c3d with 8 random bytes of the parameter section each replaced (seed 0): given
    them directly, ezc3d 1.7 crashed on 2 (segmentation fault) and hung on 1. Through read_c3d every one is
    read, or rejected with a one-line error naming the file. (Measured as well, on random corruptions with 1-11
    bytes each: behind the first versions of the check ezc3d still crashed on 2 of 240 and on 1 of 240 more,
    a parameter's group id turned into a group's or into -128; the check now rejects those too. Of 180 such
    corruptions of ktk_wheelchair_clusters/sample_static.c3d, none crashed.)"""
    base = shared("missing_markers_c3d", "walking2.c3d").read_bytes()
    start = (base[0] - 1) * 512
    nblocks = base[start + 2]
    rng = np.random.default_rng(0)
    files = []
    for trial in range(60):
        data = bytearray(base)
        for _ in range(8):
            data[start + 4 + int(rng.integers(0, nblocks * 512 - 4))] = int(rng.integers(0, 256))
        files.append(tmp_path / f"c{trial}.c3d")
        files[-1].write_bytes(bytes(data))
    lines = _read_in_a_subprocess(files)
    for f, line in zip(files, lines):
        assert line == "read" or line.startswith(f"error {f}: "), line  # (one line: no newline in the message)
    rejected = sum(line.startswith("error") for line in lines)
    assert 10 <= rejected <= 50  # (measured: 36 rejected, 34 of them by the C3D checks; 24 read)
