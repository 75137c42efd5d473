"""The native CSV recording (FORMATS.md, "Recording (CSV)"): round trip, every rejection, merging."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.io.recording import Recording, merge, read_csv, write_csv
from kinefuse.model.spec import SpecError


def _write(tmp_path, text: str, name: str = "trial.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _random_table(rng, nframes=50, ncols=7, missing=0.3):
    time = np.cumsum(rng.uniform(0.001, 0.02, nframes)) + rng.uniform(-1, 1)
    values = rng.normal(size=(nframes, ncols)) * 10.0 ** rng.integers(-12, 12, size=(nframes, ncols))
    values[rng.random((nframes, ncols)) < missing] = np.nan
    return time, values


COLUMNS7 = ("hand_pose.x", "hand_pose.y", "hand_pose.z", "hand_pose.qw", "hand_pose.qx", "hand_pose.qy",
            "wrist_gonio.angle")


# ------------------------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_is_bit_exact_including_nans(tmp_path, seed):
    rng = np.random.default_rng(seed)
    time, values = _random_table(rng)
    values[0, :] = np.nan  # a row with no readings at all
    values[:, 2] = np.nan  # a column never present
    values[3, 1] = 5e-324  # subnormal
    values[4, 1] = -0.0
    path = tmp_path / "rec.csv"
    write_csv(path, time, COLUMNS7, values)
    rec = read_csv(path)
    assert rec.columns == COLUMNS7
    assert rec.source == str(path)
    assert rec.time.dtype == np.float64 and rec.values.dtype == np.float64
    assert rec.values.shape == (50, 7)
    np.testing.assert_array_equal(rec.time, time)
    np.testing.assert_array_equal(np.isnan(rec.values), np.isnan(values))
    ok = ~np.isnan(values)
    assert np.array_equal(rec.values[ok].view(np.uint64), values[ok].view(np.uint64))  # same bits (-0.0 too)


def test_written_file_layout(tmp_path):
    path = tmp_path / "rec.csv"
    write_csv(path, np.array([0.0, 0.1]), ["a.x", "a.y"], np.array([[0.1, np.nan], [np.nan, 2.0]]))
    assert path.read_text() == "time,a.x,a.y\n0.0,0.1,\n0.1,,2.0\n"


def test_single_row_and_no_reading_columns(tmp_path):
    path = tmp_path / "rec.csv"
    write_csv(path, np.array([1.5]), ["a.x"], np.array([[3.0]]))
    rec = read_csv(path)
    assert rec.values.shape == (1, 1) and rec.values[0, 0] == 3.0
    write_csv(path, np.array([0.0, 1.0]), [], np.zeros((2, 0)))
    rec = read_csv(path)
    assert rec.values.shape == (2, 0) and rec.columns == ()


def test_missing_cells_blank_nan_and_inf(tmp_path):
    text = (
        "time, a.x , a.y,b.angle\n"
        "0.0,1.0,,nan\n"
        "0.01,  , NaN,inf\n"
        "\n"
        "0.02,-inf,3,4\r\n"
        "0.03,1e3,+2.5,\n"
    )
    rec = read_csv(_write(tmp_path, text))
    assert rec.columns == ("a.x", "a.y", "b.angle")
    expected = np.array(
        [[1.0, np.nan, np.nan], [np.nan, np.nan, np.nan], [np.nan, 3.0, 4.0], [1000.0, 2.5, np.nan]]
    )
    np.testing.assert_array_equal(rec.values, expected)
    np.testing.assert_array_equal(rec.time, [0.0, 0.01, 0.02, 0.03])


def test_quoted_cells_and_bom_read_like_plain_ones(tmp_path):
    plain = read_csv(_write(tmp_path, "time,a.x,a.y\n0,1,\n1,,2\n", "plain.csv"))
    quoted = tmp_path / "quoted.csv"
    quoted.write_bytes('\ufefftime,"a.x","a.y"\n"0","1",""\n1,,"2"\n'.encode("utf-8"))
    rec = read_csv(quoted)
    assert rec.columns == plain.columns
    np.testing.assert_array_equal(rec.values, plain.values)
    np.testing.assert_array_equal(rec.time, plain.time)


def test_recording_accessors():
    rec = Recording(
        np.array([0.0, 1.0]),
        ("hand_pose.x", "hand_pose.y", "gonio.angle", "hand_pose.z"),
        np.arange(8.0).reshape(2, 4),
        "mem",
    )
    assert rec.sensor_names() == ("hand_pose", "gonio")
    assert rec.column_index("gonio.angle") == 2
    np.testing.assert_array_equal(rec.select("hand_pose", ["z", "x"]), [[3.0, 0.0], [7.0, 4.0]])
    assert rec.select("gonio", ["angle"]).shape == (2, 1)
    with pytest.raises(SpecError, match="mem: no column 'gonio.x'"):
        rec.column_index("gonio.x")
    with pytest.raises(SpecError, match=r"mem: sensor 'hand_pose' needs column\(s\) hand_pose\.qw"):
        rec.select("hand_pose", ["x", "qw"])
    with pytest.raises(ValueError):
        rec.values[0, 0] = 1.0  # read-only


# ------------------------------------------------------------------------------------------- rejections

# (file text, pieces the one-line message must contain besides the file name)
BAD_FILES = {
    "empty": ("", ["empty file"]),
    "blank_only": ("\n\n  \n", ["empty file"]),
    "header_only": ("time,a.x,a.y\n", ["no data rows"]),
    "first_not_time": ("t,a.x\n0,1\n", ["line 1", "column 1", "'time'"]),
    "duplicate": ("time,a.x,a.y,a.x\n0,1,2,3\n", ["line 1", "column 4", "duplicate", "'a.x'"]),
    "no_dot": ("time,a.x,gonio\n0,1,2\n", ["line 1", "column 3", "'gonio'"]),
    "empty_name": ("time,a.x,\n0,1,2\n", ["line 1", "column 3", "empty column name"]),
    "too_few_cells": ("time,a.x,a.y\n0,1,2\n0.1,1\n", ["line 3", "2 cells, expected 3"]),
    "too_many_cells": ("time,a.x,a.y\n0,1,2\n0.1,1,2\n\n0.2,1,2,3\n", ["line 5", "4 cells, expected 3"]),
    "not_a_number": ("time,a.x,a.y\n0,1,2\n0.1,1,abc\n", ["line 3", "column 3", "'a.y'", "'abc'"]),
    "not_a_number_quoted": ('time,a.x,a.y\n0,1,2\n0.1,"1 2",3\n', ["line 3", "column 2", "'a.x'", "'1 2'"]),
    "missing_time": ("time,a.x\n0,1\n,2\n", ["line 3", "missing time"]),
    "nan_time": ("time,a.x\n0,1\n0.1,1\nnan,2\n", ["line 4", "missing time"]),
    "inf_time": ("time,a.x\n0,1\ninf,2\n", ["line 3", "not finite"]),
    "equal_times": ("time,a.x\n0,1\n0.1,1\n0.1,2\n", ["line 4", "line 3", "increase"]),
    "decreasing_time": ("time,a.x\n0,1\n0.2,1\n0.1,2\n", ["line 4", "increase"]),
    "decreasing_after_blank": ("time,a.x\n0,1\n\n-1,2\n", ["line 4", "line 2", "increase"]),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_is_one_line_spec_error(tmp_path, case):
    text, pieces = BAD_FILES[case]
    path = _write(tmp_path, text, f"{case}.csv")
    with pytest.raises(SpecError) as info:
        read_csv(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}:"), msg
    for piece in pieces:
        assert piece in msg, (piece, msg)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(SpecError, match="nothere.csv: no such recording file"):
        read_csv(tmp_path / "nothere.csv")
    with pytest.raises(SpecError, match="is a directory"):
        read_csv(tmp_path)


def test_binary_file(tmp_path):
    path = tmp_path / "bin.csv"
    path.write_bytes(b"time,a.x\n0,\xff\xfe\n")
    with pytest.raises(SpecError) as info:
        read_csv(path)
    assert "bin.csv" in str(info.value) and "\n" not in str(info.value)


def test_write_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError):
        write_csv(tmp_path / "x.csv", np.zeros(3), ["a.x"], np.zeros((3, 2)))
    with pytest.raises(ValueError):
        write_csv(tmp_path / "x.csv", np.zeros(2), ["a.x", "a.x"], np.zeros((2, 2)))
    with pytest.raises(ValueError):
        write_csv(tmp_path / "x.csv", np.array([0.0, np.nan]), ["a.x"], np.zeros((2, 1)))


# ------------------------------------------------------------------------------------------- merging


def test_merge_two_rates(tmp_path):
    t100 = np.arange(100) / 100.0  # 1 s at 100 Hz
    t30 = np.arange(30) / 30.0 + 0.005  # 1 s at 30 Hz, offset clock
    a = np.column_stack([np.sin(t100), np.cos(t100)])
    b = (t30**2)[:, None]
    write_csv(tmp_path / "a.csv", t100, ["m1.x", "m1.y"], a)
    write_csv(tmp_path / "b.csv", t30, ["gonio.angle"], b)
    ra, rb = read_csv(tmp_path / "a.csv"), read_csv(tmp_path / "b.csv")
    m = merge([ra, rb])
    assert m.columns == ("m1.x", "m1.y", "gonio.angle")
    assert m.sensor_names() == ("m1", "gonio")
    np.testing.assert_array_equal(m.time, np.union1d(t100, t30))
    assert np.all(np.diff(m.time) > 0)
    ia = np.searchsorted(m.time, t100)
    ib = np.searchsorted(m.time, t30)
    np.testing.assert_array_equal(m.values[ia, :2], a)
    np.testing.assert_array_equal(m.values[ib, 2:], b)
    others = np.setdiff1d(np.arange(m.nframes), ia)
    assert np.all(np.isnan(m.values[others, :2]))
    assert np.all(np.isnan(np.delete(m.values[:, 2], ib)))
    assert str(tmp_path / "a.csv") in m.source and str(tmp_path / "b.csv") in m.source


def test_merge_shares_rows_at_common_times():
    # 100 Hz and 50 Hz clocks computed two ways: every 50 Hz time is one of the 100 Hz rows
    ra = Recording(np.arange(10) / 100.0, ("a.x",), np.ones((10, 1)), "a")
    rb = Recording(np.arange(5) * 0.02, ("b.x",), 2 * np.ones((5, 1)), "b")
    m = merge([ra, rb])
    assert m.nframes == 10
    np.testing.assert_array_equal(m.time, ra.time)
    np.testing.assert_array_equal(m.values[::2, 1], 2.0)
    assert np.all(np.isnan(m.values[1::2, 1]))
    assert np.all(m.values[:, 0] == 1.0)


def test_merge_duplicate_column_is_spec_error():
    ra = Recording(np.arange(3.0), ("a.x", "b.y"), np.zeros((3, 2)), "first.csv")
    rb = Recording(np.arange(3.0) + 0.5, ("b.y",), np.zeros((3, 1)), "second.csv")
    with pytest.raises(SpecError) as info:
        merge([ra, rb])
    msg = str(info.value)
    assert "second.csv" in msg and "first.csv" in msg and "'b.y'" in msg and "\n" not in msg


def test_written_files_take_the_fast_reader(tmp_path):
    # a file write_csv wrote is parsed by numpy's C reader, not the careful per-row fallback
    from kinefuse.io.recording import _fast_table

    rng = np.random.default_rng(5)
    time, values = _random_table(rng, nframes=20, ncols=7, missing=0.5)
    values[:, -1] = np.nan  # empty last cells
    path = tmp_path / "rec.csv"
    write_csv(path, time, COLUMNS7, values)
    data = _fast_table(path.read_text(), 8)
    assert data is not None
    np.testing.assert_array_equal(data[:, 1:], values)
