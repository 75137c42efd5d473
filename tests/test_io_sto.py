"""OpenSim Storage files (kinefuse.io.sto): the real OpenSim/OpenSense files, the .mot writer, and bad input."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from kinefuse.io import sto
from kinefuse.io.sto import Storage, read_sto, write_mot
from kinefuse.model.spec import SpecError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

#: Real files whose header counts are known not to match their data (asserted as such, with the warning).
KNOWN_COUNT_MISMATCH = {
    # opensim-core Examples/Moco/example3DWalking/coordinates.sto: 31 coordinates + time, header says 40.
    "rajagopal_walk/coordinates.sto": {"nColumns": 32},
}


def data_file(rel: str) -> Path:
    """A file of the shared real-data folder; skips the test when the folder (or the file) is absent."""
    if not DATA.is_dir():
        pytest.skip(f"real-data folder {DATA} is absent")
    path = DATA / rel
    if not path.is_file():
        pytest.skip(f"real-data file {path} is absent")
    return path


def _real_files() -> list[str | None]:
    if not DATA.is_dir():
        return [None]  # one test, which skips with the reason
    return sorted(str(p.relative_to(DATA)) for p in DATA.rglob("*") if p.suffix.lower() in (".sto", ".mot"))


def _split_text(path: Path) -> tuple[list[str], list[str], list[list[str]]]:
    """An independent, plain-string parse: header lines, labels, data cells (no numeric conversion)."""
    lines = path.read_text().split("\n")
    end = next(i for i, line in enumerate(lines) if line.strip().lower() == "endheader")
    labels = [s.strip() for s in lines[end + 1].split("\t")]
    rows = [line.split("\t") for line in lines[end + 2:] if line.strip()]
    return lines[:end], labels, rows


def _stated(header_lines: list[str], key: str) -> int | None:
    for line in header_lines:
        k, eq, v = line.partition("=")
        if eq and k.strip() == key:
            return int(v.strip())
    return None


# --- 1. every real file ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rel", _real_files())
def test_every_real_storage_file_reads_and_matches_its_header_counts(rel: str | None) -> None:
    path = data_file(rel if rel is not None else "<any>")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = read_sto(path)
    header_lines, labels, rows = _split_text(path)
    assert s.source == str(path)
    assert s.time.dtype == np.float64 and s.values.dtype == np.float64
    assert s.columns == tuple(labels[1:])
    assert len(s.time) == len(rows)
    assert np.all(np.diff(s.time) > 0)
    actual = {"nRows": len(s.time), "nColumns": 1 + len(s.columns)}
    expected_mismatch = KNOWN_COUNT_MISMATCH.get(rel, {})
    for key, n in actual.items():
        stated = _stated(header_lines, key)
        if stated is None:
            continue
        assert s.header[key] == str(stated)
        if key in expected_mismatch:
            assert n == expected_mismatch[key] != stated
            assert any(f"{key}={stated}" in str(w.message) for w in caught)
        else:
            assert stated == n, f"{rel}: {key}={stated} but {n} in the data"
    if not expected_mismatch:
        assert not caught, [str(w.message) for w in caught]


@pytest.mark.parametrize("rel", ["gait2354_walk/subject01_walk1_grf.mot", "opensense_imu/walking_orientations.sto",
                                 "rajagopal_walk/coordinates.sto"])
def test_line_by_line_parse_agrees_with_the_numpy_parse(rel: str, monkeypatch: pytest.MonkeyPatch) -> None:
    path = data_file(rel)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = read_sto(path)
        monkeypatch.setattr(sto, "_parse_fast", lambda *args, **kwargs: None)
        slow = read_sto(path)
    np.testing.assert_array_equal(fast.time, slow.time)
    np.testing.assert_array_equal(fast.values, slow.values)


# --- 2. an OpenSim 3 IK result -----------------------------------------------------------------------------------


def test_gait2354_ik_result() -> None:
    path = data_file("gait2354_walk/subject01_walk1_ik.mot")
    s = read_sto(path)
    assert s.name == "Coordinates"
    assert s.in_degrees is True
    assert s.values.shape == (73, 23) and s.time.shape == (73,)
    assert s.columns[0] == "pelvis_tilt" and s.columns[-1] == "lumbar_rotation"
    assert {"pelvis_tx", "hip_flexion_r", "knee_angle_r", "ankle_angle_l", "mtp_angle_l"} <= set(s.columns)
    assert s.time[0] == pytest.approx(0.4) and s.time[-1] == pytest.approx(1.6)
    assert s.header["nRows"] == "73" and s.header["nColumns"] == "24" and s.header["version"] == "1"

    _, labels, rows = _split_text(path)
    first = dict(zip(labels, (float(c) for c in rows[0])))
    assert s.time[0] == first["time"]
    for name in ("pelvis_tilt", "pelvis_ty", "hip_flexion_r", "knee_angle_r", "lumbar_rotation"):
        assert s.column(name)[0] == first[name]
    np.testing.assert_array_equal(s.values[0], [float(c) for c in rows[0][1:]])
    # The same cells as printed in the file.
    assert s.column("pelvis_tilt")[0] == 4.84455933
    assert s.column("hip_flexion_r")[0] == 20.01810174
    assert s.column("knee_angle_r")[0] == -54.91982332


def test_unknown_column_names_the_file_and_close_labels() -> None:
    columns = ("knee_angle_r", "knee_angle_l", "/jointset/hip_r/hip_flexion_r/value")
    s = Storage(name="x", time=np.array([0.0, 1.0]), columns=columns, values=np.zeros((2, 3)), in_degrees=True,
                source="walk.mot")
    with pytest.raises(SpecError) as e:
        s.column("knee_angle")
    assert str(e.value).startswith("walk.mot: no column 'knee_angle'") and "'knee_angle_r'" in str(e.value)
    with pytest.raises(SpecError, match="hip_flexion_r/value"):
        s.column("hip_flexion_r")
    with pytest.raises(SpecError, match="columns are 'knee_angle_r'"):
        s.column("zzz")


# --- 3. an OpenSense orientation file -----------------------------------------------------------------------------


def test_opensense_orientations_are_quaternions() -> None:
    path = data_file("opensense_imu/walking_orientations.sto")
    s = read_sto(path)
    _, labels, rows = _split_text(path)
    assert s.header["DataType"] == "Quaternion"
    assert float(s.header["DataRate"]) == 100.0
    assert s.in_degrees is None
    assert s.columns == tuple(labels[1:]) and "pelvis_imu" in s.columns
    assert all(c.endswith("_imu") for c in s.columns)
    assert s.values.shape == (len(rows), len(s.columns), 4)
    finite = np.all(np.isfinite(s.values), axis=-1)
    assert finite.any()
    np.testing.assert_allclose(np.linalg.norm(s.values[finite], axis=-1), 1.0, atol=1e-4)
    # w,x,y,z in the file's order.
    pelvis = labels.index("pelvis_imu")
    np.testing.assert_array_equal(s.column("pelvis_imu")[0], [float(v) for v in rows[0][pelvis].split(",")])


# --- 4. the writer ------------------------------------------------------------------------------------------------


def _expected_header(name: str, n_rows: int, n_cols: int, in_degrees: bool) -> list[str]:
    angles = ["Angles are in degrees."] if in_degrees else []
    return [name, "version=1", f"nRows={n_rows}", f"nColumns={n_cols}", f"inDegrees={'yes' if in_degrees else 'no'}",
            "", "Units are S.I. units (second, meters, Newtons, ...)", *angles, "", "endheader"]


@pytest.mark.parametrize("in_degrees", [True, False])
def test_write_then_read_round_trip(tmp_path: Path, in_degrees: bool) -> None:
    rng = np.random.default_rng(7)
    time = 0.25 + np.arange(40) / 60.0
    columns = ("pelvis_tilt", "pelvis_tx", "knee_angle_r")
    values = rng.normal(scale=[30.0, 0.5, 60.0], size=(40, 3))
    values[3, 1] = np.nan
    values[10, :] = np.nan
    path = tmp_path / "out.mot"
    write_mot(path, time, columns, values, name="Coordinates", in_degrees=in_degrees)

    lines = path.read_text().split("\n")
    head = _expected_header("Coordinates", 40, 4, in_degrees)
    assert lines[:len(head)] == head
    assert lines[len(head)] == "time\tpelvis_tilt\tpelvis_tx\tknee_angle_r"
    assert len(lines) == len(head) + 1 + 40 + 1  # the last row ends with a newline
    assert path.read_text().endswith("\n")

    s = read_sto(path)
    assert s.name == "Coordinates" and s.in_degrees is in_degrees and s.columns == columns
    np.testing.assert_allclose(s.time, time, rtol=0, atol=1e-8)
    np.testing.assert_allclose(s.values, values, rtol=0, atol=1e-8, equal_nan=True)
    assert np.isnan(s.values[3, 1]) and np.all(np.isnan(s.values[10]))
    assert np.isfinite(s.values).sum() == np.isfinite(values).sum()


def test_write_reproduces_an_opensim_ik_file_byte_for_byte(tmp_path: Path) -> None:
    original = data_file("gait2354_walk/subject01_walk1_ik.mot")
    s = read_sto(original)
    write_mot(tmp_path / "again.mot", s.time, s.columns, s.values, name=s.name, in_degrees=bool(s.in_degrees))
    assert (tmp_path / "again.mot").read_bytes() == original.read_bytes()


def test_write_nan_cells_as_nan(tmp_path: Path) -> None:
    write_mot(tmp_path / "n.mot", [0.0, 0.5], ["a"], [[np.nan], [1.5]])
    assert (tmp_path / "n.mot").read_text().split("\n")[-3].split("\t")[1].strip() == "nan"
    assert np.isnan(read_sto(tmp_path / "n.mot").values[0, 0])


@pytest.mark.parametrize("time, columns, values", [
    ([[0.0, 1.0]], ["a"], [[1.0], [2.0]]),      # time not 1-D
    ([0.0, 1.0], ["a", "b"], [[1.0], [2.0]]),   # values / columns disagree
    ([0.0, 1.0], ["a"], [1.0, 2.0]),            # values not 2-D
    ([0.0, 1.0], ["a\tb"], [[1.0], [2.0]]),     # tab in a label
    ([0.0, 1.0], [""], [[1.0], [2.0]]),         # empty label
    ([0.0, 1.0], ["time"], [[1.0], [2.0]]),     # time among the columns
    ([1.0, 1.0], ["a"], [[1.0], [2.0]]),        # time not increasing
    ([0.0, np.nan], ["a"], [[1.0], [2.0]]),     # time not finite
])
def test_write_rejects_bad_shapes_and_labels(tmp_path: Path, time, columns, values) -> None:
    with pytest.raises(ValueError):
        write_mot(tmp_path / "bad.mot", time, columns, values)
    assert not (tmp_path / "bad.mot").exists()


def test_write_rejects_a_multiline_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        write_mot(tmp_path / "bad.mot", [0.0], ["a"], [[1.0]], name="two\nlines")


# --- 5. bad and unusual input ---------------------------------------------------------------------------------------

HEAD = "Coordinates\nversion=1\ninDegrees=yes\nendheader\n"  # labels on line 5, first row on line 6
QUAT = "DataRate=100\nDataType=Quaternion\nendheader\ntime\ta\tb\n"  # first row on line 5

BAD = {
    # name: (file text or None for no file, line number expected in the message or None, text in the message)
    "no file": (None, None, "no such file"),
    "empty": ("", None, "empty file"),
    "blank": ("\n  \n\t\n", None, "empty file"),
    "no endheader": ("Coordinates\nversion=1\ntime\ta\n0\t1\n", None, "endheader"),
    "no labels": ("Coordinates\nendheader\n", 2, "no column-label line"),
    "only blank after endheader": ("Coordinates\nendheader\n\n   \n", 2, "no column-label line"),
    "first label not time": ("Coordinates\nendheader\nframe\ta\n0\t1\n", 3, "'frame', expected 'time'"),
    "empty label": ("Coordinates\nendheader\ntime\t\ta\n0\t1\t2\n", 3, "empty label"),
    "too few cells": (HEAD + "time\ta\tb\n0\t1\t2\n0.1\t1\n", 7, "2 values, expected 3"),
    "too many cells": (HEAD + "time\ta\tb\n0\t1\t2\t3\n", 6, "4 values, expected 3"),
    "too few, whitespace": (HEAD + "time a b\n0 1 2\n0.1 1\n", 7, "2 values, expected 3"),
    "not a number": (HEAD + "time\ta\tb\n0\t1\t2\n0.1\t1\tabc\n", 7, "column 'b': 'abc' is not a number"),
    "comma in a scalar file": (HEAD + "time\ta\n0\t1,5\n", 6, "column 'a': '1,5' is not a number"),
    "time not a number": (HEAD + "time\ta\nx\t1\n", 6, "column 'time'"),
    "time empty": (HEAD + "time\ta\n0\t1\n\t2\n", 7, "time is nan"),
    "time repeated": (HEAD + "time\ta\n0\t1\n0.1\t2\n0.1\t3\n", 8, "strictly increasing"),
    "time decreasing": (HEAD + "time\ta\n0\t1\n0.2\t2\n0.1\t3\n", 8, "strictly increasing"),
    "quaternion with 3 numbers": (QUAT + "0\t1,0,0,0\t1,0,0\n", 5,
                                  "column 'b': '1,0,0' has 3 comma-separated numbers, expected 4"),
    "quaternion with 5 numbers": (QUAT + "0\t1,0,0,0\t1,0,0,0,0\n", 5, "has 5 comma-separated numbers"),
    "quaternion cells swapping a number": (QUAT + "0\t1,0,0\t0,1,0,0,0\n", 5, "column 'a'"),
    "quaternion part not a number": (QUAT + "0\t1,0,0,0\t1,0,x,0\n0.01\t1,0,0,0\t1,0,0,0\n", 5,
                                     "column 'b': 'x' is not a number"),
    "quaternion part empty": (QUAT + "0\t1,0,0,0\t1,,0,0\n", 5, "column 'b': '' is not a number"),
    "bad inDegrees": ("Coordinates\ninDegrees=maybe\nendheader\ntime\ta\n0\t1\n", 2, "inDegrees='maybe'"),
    "unknown DataType": ("DataType=Mat33\nendheader\ntime\ta\n0\t1\n", 1, "unsupported DataType='Mat33'"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_naming_file_and_line(tmp_path: Path, case: str) -> None:
    text, line, fragment = BAD[case]
    path = tmp_path / "bad.sto"
    if text is not None:
        path.write_text(text)
    with pytest.raises(SpecError) as e:
        read_sto(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ")
    assert "\n" not in msg
    assert fragment in msg
    if line is not None:
        assert f": line {line}: " in msg


def test_wrong_cell_count_message_is_exact(tmp_path: Path) -> None:
    path = tmp_path / "short.mot"
    path.write_text(HEAD + "time\t" + "\t".join(f"c{i}" for i in range(23)) + "\n"
                    + "\t".join(["0"] * 24) + "\n" + "\t".join(["0.1"] * 23) + "\n")
    with pytest.raises(SpecError) as e:
        read_sto(path)
    assert str(e.value) == f"{path}: line 7: 23 values, expected 24"


def test_a_directory_is_not_a_storage_file(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=f"^{tmp_path}: cannot read"):
        read_sto(tmp_path)


@pytest.mark.parametrize("key, stated, fragment", [("nRows", 5, "nRows=5 but the file has 2 data rows"),
                                                    ("nColumns", 4, "nColumns=4 but the file has 3 columns")])
def test_header_counts_disagreeing_only_warn(tmp_path: Path, key: str, stated: int, fragment: str) -> None:
    counts = {"nRows": 2, "nColumns": 3, key: stated}
    path = tmp_path / "counts.mot"
    path.write_text(f"Coordinates\nversion=1\nnRows={counts['nRows']}\nnColumns={counts['nColumns']}\ninDegrees=no\n"
                    "endheader\ntime\ta\tb\n0\t1\t2\n0.1\t3\t4\n")
    with pytest.warns(UserWarning, match=fragment) as caught:
        s = read_sto(path)
    assert str(caught[0].message).startswith(f"{path}: line {3 if key == 'nRows' else 4}: ")
    assert s.values.shape == (2, 2) and s.in_degrees is False


def test_legacy_datarows_datacolumns_header(tmp_path: Path) -> None:
    path = tmp_path / "old.mot"
    path.write_text("old_motion.mot\ndatacolumns 3\ndatarows 2\nrange 0 0.1\nendheader\ntime a b\n0 1 2\n0.1 3 4\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = read_sto(path)
    assert s.name == "old_motion.mot" and s.in_degrees is None
    assert s.header == {"datacolumns": "3", "datarows": "2"}
    np.testing.assert_array_equal(s.values, [[1, 2], [3, 4]])
    path.write_text("old_motion.mot\ndatacolumns 3\ndatarows 7\nendheader\ntime a b\n0 1 2\n0.1 3 4\n")
    with pytest.warns(UserWarning, match="datarows=7 but the file has 2 data rows"):
        read_sto(path)


def test_lenient_forms(tmp_path: Path) -> None:
    """Empty and nan cells, padded cells, trailing tabs, CRLF, blank lines, spaced header, mixed separators."""
    path = tmp_path / "odd.sto"
    path.write_text("My data\t\t\r\n nRows = 4\t\r\ninDegrees=NO\r\nfree text, with = in it\r\n  EndHeader \t\r\n"
                    "time\ta\tb\t\r\n"
                    "  0.0\t  1.5\t\r\n"
                    "0.1\tnan\t-2e-3\t\t\r\n"
                    "\r\n"
                    "0.2   NaN   7\r\n"
                    "0.3\t\t8\r\n")
    s = read_sto(path)
    assert s.name == "My data" and s.in_degrees is False and s.header == {"nRows": "4", "inDegrees": "NO"}
    np.testing.assert_array_equal(s.time, [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(s.values, [[1.5, np.nan], [np.nan, -2e-3], [np.nan, 7.0], [np.nan, 8.0]])


def test_name_and_empty_body(tmp_path: Path) -> None:
    path = tmp_path / "named.sto"
    path.write_text("inDegrees=yes\nname=walking_IK\nDataType=double\nversion=3\nendheader\ntime\tq1\tq2\n")
    s = read_sto(path)
    assert s.name == "walking_IK" and s.in_degrees is True
    assert s.time.shape == (0,) and s.values.shape == (0, 2)
    path.write_text("DataType=Quaternion\nendheader\ntime\timu\n")
    assert read_sto(path).name == "" and read_sto(path).values.shape == (0, 1, 4)


def test_quaternion_nan_and_empty_cells(tmp_path: Path) -> None:
    path = tmp_path / "q.sto"
    path.write_text(QUAT + "0\t1,0,0,0\tnan\n0.01\t\t0.5,0.5,0.5,0.5\n0.02\tnan,nan,nan,nan\t0,1,0,0\n")
    s = read_sto(path)
    assert s.values.shape == (3, 2, 4)
    assert np.all(np.isnan(s.values[0, 1])) and np.all(np.isnan(s.values[1, 0])) and np.all(np.isnan(s.values[2, 0]))
    np.testing.assert_array_equal(s.values[1, 1], [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(s.column("a")[0], [1, 0, 0, 0])
    path.write_text("DataType=Vec3\nendheader\ntime\tacc\n0\t0,0,9.81\n")
    np.testing.assert_array_equal(read_sto(path).values, [[[0.0, 0.0, 9.81]]])
