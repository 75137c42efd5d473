"""Mapping files (``*.map.toml``) and Xsens MT Manager exports: kinefuse.io.mapping, kinefuse.io.xsens.

Real data (``shared/data``, never copied into the repository) is read both through the readers and by an
independent parse of the file text in this module (``csv`` module, ``str.split``); tests that need a data file
skip, naming it, when it is absent.
"""

from __future__ import annotations

import csv
import glob
import math
import os
import xml.etree.ElementTree as ET
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from kinefuse.io.mapping import UNITS, read_mapping
from kinefuse.io.sto import read_sto
from kinefuse.io.xsens import (
    COUNTER_MODULUS,
    align_xsens,
    euler_zyx_to_quat,
    read_xsens,
)
from kinefuse.model import rotations as rot
from kinefuse.model.spec import SpecError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RING = DATA / "ring_chain" / "trial1"
OPENSENSE = DATA / "opensense_imu"
TRIAL009 = OPENSENSE / "xsens_raw_trial009"
GYRO_TEST = OPENSENSE / "xsens_gyro_test"
XSENS_FILES = sorted(glob.glob(str(OPENSENSE / "**" / "MT_*.txt"), recursive=True))

#: Quaternions computed from 6-decimal matrices agree with OpenSim's to rounding (observed 3e-16).
QUAT_TOL = 1e-12


def need(*paths: Path) -> None:
    for p in paths:
        if not p.exists():
            pytest.skip(f"shared data file {p} is not present")


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def toml_str(p: Path | str) -> str:
    """A TOML basic string of a path (backslashes escaped)."""
    return '"' + str(p).replace("\\", "\\\\") + '"'


def parse_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Independent parse: '#' lines skipped, then a header and float rows (empty cell -> NaN)."""
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    return rows[0], np.array([[float(c) if c.strip() else math.nan for c in r] for r in rows[1:]])


# --------------------------------------------------------------------------------------------- ring_chain

SEGS = range(1, 6)
XYZ = ("x", "y", "z")


def imu_mapping(file: str, rate: float = 40.0) -> str:
    text = f"[[sources]]\nfile = {file}\nrate = {rate}\ncomment = \"#\"\n"
    for k in SEGS:
        for kind, unit in (("acc", "m/s^2"), ("gyr", "rad/s"), ("mag", "au")):
            cols = ", ".join(f'"seg{k}_{kind}_{a}"' for a in "xyz")
            text += f'[[sources.channels]]\nsensor = "imu{k}_{kind}"\ncolumns = [{cols}]\nunit = "{unit}"\n'
    return text


def omc_mapping(file: str) -> str:
    text = f"[[sources]]\nfile = {file}\nrate = 30\ncomment = \"#\"\n"
    for k in SEGS:
        for m in range(1, 5):
            cols = ", ".join(f'"seg{k}_marker{m}_{a}"' for a in "xyz")
            text += f'[[sources.channels]]\nsensor = "seg{k}_m{m}"\ncolumns = [{cols}]\nunit = "m"\n'
        cols = ", ".join(f'"seg{k}_quat_{a}"' for a in "wxyz")
        text += f'[[sources.channels]]\nsensor = "seg{k}_q"\ncolumns = [{cols}]\nunit = "1"\n'
    return text


@pytest.mark.parametrize("name", ["imu_rigid.csv", "imu_nonrigid.csv"])
def test_ring_chain_imu(tmp_path: Path, name: str) -> None:
    need(RING / name)
    # the file relative to the mapping file (FORMATS.md), here through ../..
    rel = os.path.relpath(RING / name, tmp_path)
    rec = read_mapping(write(tmp_path / "imu.map.toml", imu_mapping(toml_str(rel))))
    header, raw = parse_csv(RING / name)
    assert rec.values.shape == (2650, 45) == raw.shape
    assert rec.source == str(tmp_path / "imu.map.toml")
    # 40 Hz from the first sample at 0
    np.testing.assert_array_equal(rec.time, np.arange(2650) / 40.0)
    np.testing.assert_allclose(np.diff(rec.time), 0.025, rtol=0, atol=1e-12)
    # every value equals the text's, in the column the mapping names
    for k in SEGS:
        for kind in ("acc", "gyr", "mag"):
            for a in "xyz":
                got = rec.values[:, rec.column_index(f"imu{k}_{kind}.{a}")]
                np.testing.assert_array_equal(got, raw[:, header.index(f"seg{k}_{kind}_{a}")])
    # SI units as the README says: the accelerometers see gravity (m/s^2), the chain rests at the start (rad/s)
    acc1 = rec.select("imu1_acc", XYZ)
    assert 9.0 < float(np.linalg.norm(acc1[:20], axis=1).mean()) < 10.6
    assert float(np.abs(rec.select("imu1_gyr", XYZ)[:20]).max()) < 0.1
    assert not np.isnan(rec.values).any()


def test_ring_chain_omc(tmp_path: Path) -> None:
    need(RING / "omc.csv")
    rec = read_mapping(write(tmp_path / "omc.map.toml", omc_mapping(toml_str(RING / "omc.csv"))))
    header, raw = parse_csv(RING / "omc.csv")
    assert rec.values.shape == (1988, 80) == raw.shape
    np.testing.assert_array_equal(rec.time, np.arange(1988) / 30.0)
    for k in SEGS:
        for m in range(1, 5):
            for a in "xyz":
                np.testing.assert_array_equal(rec.values[:, rec.column_index(f"seg{k}_m{m}.{a}")],
                                              raw[:, header.index(f"seg{k}_marker{m}_{a}")])
        q = rec.select(f"seg{k}_q", ["qw", "qx", "qy", "qz"])
        np.testing.assert_array_equal(q, raw[:, [header.index(f"seg{k}_quat_{a}") for a in "wxyz"]])
        ok = ~np.isnan(q).any(axis=1)
        np.testing.assert_allclose(np.linalg.norm(q[ok], axis=1), 1.0, atol=1e-6)
        assert np.isnan(q[~ok]).all()  # a missing orientation is missing in all four components
    # README: 2.2 % NaN. Observed: only segment orientations are missing (markers never), in about 11 % of the
    # frames of segments 1, 2, 3 and 5 and never for segment 4.
    nan = float(np.isnan(rec.values).mean())
    assert 0.020 < nan < 0.024
    assert nan == float(np.isnan(raw).mean())
    markers = [c for c in rec.columns if "_m" in c.split(".")[0]]
    assert not np.isnan(rec.values[:, [rec.column_index(c) for c in markers]]).any()
    # markers in metres: the chain's segments are about 0.2 m apart
    d = np.linalg.norm(rec.select("seg1_m1", XYZ)[0] - rec.select("seg5_m1", XYZ)[0])
    assert 0.3 < d < 1.5


def test_ring_chain_imu_and_omc_merged(tmp_path: Path) -> None:
    need(RING / "imu_rigid.csv", RING / "omc.csv")
    imu = imu_mapping(toml_str(RING / "imu_rigid.csv"))
    omc = omc_mapping(toml_str(RING / "omc.csv"))
    rec = read_mapping(write(tmp_path / "both.map.toml", imu + "\n" + omc))
    # the union of k/40 (2650 samples) and k/30 (1988 samples): 663 common instants (multiples of 0.1 s)
    t_imu = {Fraction(k, 40) for k in range(2650)}
    t_omc = {Fraction(k, 30) for k in range(1988)}
    union = sorted(t_imu | t_omc)
    assert rec.nframes == len(union) == 2650 + 1988 - 663
    np.testing.assert_allclose(rec.time, [float(t) for t in union], rtol=0, atol=1e-12)
    is_imu = np.array([t in t_imu for t in union])
    is_omc = np.array([t in t_omc for t in union])
    acc = rec.select("imu3_acc", XYZ)
    marker = rec.select("seg3_m2", XYZ)
    assert not np.isnan(acc[is_imu]).any() and np.isnan(acc[~is_imu]).all()
    assert not np.isnan(marker[is_omc]).any() and np.isnan(marker[~is_omc]).all()
    # the same readings as each source alone, at their own times
    alone = read_mapping(write(tmp_path / "imu.map.toml", imu))
    np.testing.assert_array_equal(acc[is_imu], alone.select("imu3_acc", XYZ))
    row = int(np.flatnonzero(np.isclose(rec.time, 0.1))[0])
    assert is_imu[row] and is_omc[row]


# --------------------------------------------------------------------------------------------- units

UNIT_CSV = """# exported by some lab system
# units: g, deg/s, deg, mm, cm, uT
t,a_x,a_y,a_z,w_x,w_y,w_z,ang,p_x,p_y,p_z,c_x,c_y,c_z,m_x,m_y,m_z,q0,q1,q2,q3
0.0,1,0,-2.5,180,90,-45,90,1000,12.5,-3,3,-250,0.5,50,0,-20,1,0,0,0
# a comment line between data rows
0.5,0,1,0,360,0,0,-180,0,0,0,0,0,0,0,0,0,0.5,0.5,0.5,0.5
1.25,,0.5,,,,,45,,,,,,,,,,,,,
"""

UNIT_MAP = """
[[sources]]
file = "units.csv"
time = "t"
time_offset = 1.5
comment = "#"
[[sources.channels]]
sensor = "acc"
columns = ["a_x", "a_y", "a_z"]
unit = "g"
[[sources.channels]]
sensor = "gyro"
columns = ["w_x", "w_y", "w_z"]
unit = "deg/s"
axes = ["-y", "x", "z"]
[[sources.channels]]
sensor = "elbow"
columns = ["ang"]
unit = "deg"
[[sources.channels]]
sensor = "mk_mm"
columns = ["p_x", "p_y", "p_z"]
unit = "mm"
[[sources.channels]]
sensor = "mk_cm"
columns = ["c_x", "c_y", "c_z"]
unit = "cm"
axes = ["z", "-x", "-y"]
[[sources.channels]]
sensor = "mag"
columns = ["m_x", "m_y", "m_z"]
unit = "uT"
[[sources.channels]]
sensor = "ori"
columns = ["q0", "q1", "q2", "q3"]
unit = "1"
"""


def test_unit_conversions_axes_offset_comments(tmp_path: Path) -> None:
    write(tmp_path / "units.csv", UNIT_CSV)
    rec = read_mapping(write(tmp_path / "units.map.toml", UNIT_MAP))
    assert rec.columns == (
        "acc.x", "acc.y", "acc.z", "gyro.x", "gyro.y", "gyro.z", "elbow.angle", "mk_mm.x", "mk_mm.y", "mk_mm.z",
        "mk_cm.x", "mk_cm.y", "mk_cm.z", "mag.x", "mag.y", "mag.z", "ori.qw", "ori.qx", "ori.qy", "ori.qz")
    # comment lines (also between data rows) are skipped; time_offset is added to the time column
    np.testing.assert_array_equal(rec.time, [1.5, 2.0, 2.75])
    v = {c: rec.values[:, j] for j, c in enumerate(rec.columns)}
    # g -> m/s^2 (9.80665 exactly)
    assert (v["acc.x"][0], v["acc.y"][0], v["acc.z"][0]) == (9.80665, 0.0, -2.5 * 9.80665)
    # deg/s -> rad/s, then out_x = -in_y, out_y = in_x, out_z = in_z
    assert (v["gyro.x"][0], v["gyro.y"][0], v["gyro.z"][0]) == (-math.pi / 2, math.pi, -math.pi / 4)
    assert (v["gyro.x"][1], v["gyro.y"][1], v["gyro.z"][1]) == (-0.0, 2 * math.pi, 0.0)
    # deg -> rad, a 1-column channel is '<sensor>.angle'
    np.testing.assert_array_equal(v["elbow.angle"], [math.pi / 2, -math.pi, math.pi / 4])
    # mm and cm -> m (exactly the decimal value); cm with axes out = (in_z, -in_x, -in_y)
    assert (v["mk_mm.x"][0], v["mk_mm.y"][0], v["mk_mm.z"][0]) == (1.0, 0.0125, -0.003)
    assert (v["mk_cm.x"][0], v["mk_cm.y"][0], v["mk_cm.z"][0]) == (0.005, -0.03, 2.5)
    # uT -> T
    assert (v["mag.x"][0], v["mag.y"][0], v["mag.z"][0]) == (5e-05, 0.0, -2e-05)
    # unit '1' unchanged, 4 columns -> qw qx qy qz
    np.testing.assert_array_equal(rec.select("ori", ["qw", "qx", "qy", "qz"])[:2], [[1, 0, 0, 0], [.5, .5, .5, .5]])
    # empty cells are missing readings
    assert np.isnan(v["acc.x"][2]) and v["acc.y"][2] == 0.5 * 9.80665 and np.isnan(v["acc.z"][2])
    assert np.isnan(rec.select("gyro", XYZ)[2]).all()


def test_every_unit_listed_in_formats_is_accepted(tmp_path: Path) -> None:
    assert set(UNITS) == {"m", "mm", "cm", "rad", "deg", "m/s^2", "g", "rad/s", "deg/s", "uT", "au", "1"}
    write(tmp_path / "one.csv", "v\n2\n4\n")
    expect = {"m": 2.0, "mm": 0.002, "cm": 0.02, "rad": 2.0, "deg": math.radians(2.0), "m/s^2": 2.0,
              "g": 2 * 9.80665, "rad/s": 2.0, "deg/s": math.radians(2.0), "uT": 2e-6, "au": 2.0, "1": 2.0}
    for unit in UNITS:
        m = write(tmp_path / "one.map.toml",
                  f'[[sources]]\nfile = "one.csv"\nrate = 2\n[[sources.channels]]\nsensor = "s"\n'
                  f'columns = ["v"]\nunit = "{unit}"\n')
        rec = read_mapping(m)
        assert rec.values[0, 0] == pytest.approx(expect[unit], rel=1e-15), unit


def test_rate_based_time_components_and_split_pose(tmp_path: Path) -> None:
    write(tmp_path / "pose.csv", "x;y;z;qw;qx;qy;qz;flex;abd\n" + "\n".join(
        ";".join(str(i * 10 + j) for j in range(9)) for i in range(5)) + "\n")
    m = write(tmp_path / "pose.map.toml", """
[[sources]]
file = "pose.csv"
rate = 8.0
time_offset = -0.25
[[sources.channels]]
sensor = "hand_pose"
columns = ["x", "y", "z"]
unit = "mm"
[[sources.channels]]
sensor = "hand_pose"
columns = ["qw", "qx", "qy", "qz"]
unit = "1"
[[sources.channels]]
sensor = "knee"
columns = ["flex", "abd"]
components = ["flex", "abd"]
unit = "deg"
[[sources.channels]]
sensor = "wrist"
columns = "flex"
components = ["y"]
unit = "rad"
""")
    rec = read_mapping(m)
    # rate-based: row / rate, plus the offset (a ';'-delimited header is detected)
    np.testing.assert_array_equal(rec.time, np.arange(5) / 8.0 - 0.25)
    assert rec.columns == ("hand_pose.x", "hand_pose.y", "hand_pose.z", "hand_pose.qw", "hand_pose.qx",
                           "hand_pose.qy", "hand_pose.qz", "knee.flex", "knee.abd", "wrist.y")
    np.testing.assert_array_equal(rec.values[:, 0], np.array([0, 10, 20, 30, 40]) / 1000)
    np.testing.assert_array_equal(rec.values[:, 3], [3, 13, 23, 33, 43])
    np.testing.assert_array_equal(rec.values[:, 8], np.deg2rad([8, 18, 28, 38, 48]))
    np.testing.assert_array_equal(rec.values[:, 9], [7, 17, 27, 37, 47])


def test_quoted_and_tab_separated_csv(tmp_path: Path) -> None:
    write(tmp_path / "q.csv", '"time (s)","ang, deg"\n0,"10"\n"0.5",20\n')
    write(tmp_path / "t.csv", "time\tang\n0\t1\n1\t\n2\tnan\n")
    for name, col in (("q.csv", "ang, deg"), ("t.csv", "ang")):
        tcol = "time (s)" if name == "q.csv" else "time"
        m = write(tmp_path / "q.map.toml", f'[[sources]]\nfile = "{name}"\ntime = "{tcol}"\n'
                  f'[[sources.channels]]\nsensor = "j"\ncolumns = ["{col}"]\nunit = "deg"\n')
        rec = read_mapping(m)
        assert rec.columns == ("j.angle",)
        if name == "q.csv":
            np.testing.assert_array_equal(rec.time, [0.0, 0.5])
            np.testing.assert_array_equal(rec.values[:, 0], np.deg2rad([10.0, 20.0]))
        else:
            np.testing.assert_array_equal(rec.time, [0.0, 1.0, 2.0])
            assert rec.values[0, 0] == math.radians(1.0) and np.isnan(rec.values[1:, 0]).all()


# --------------------------------------------------------------------------------------------- xsens


def raw_xsens(path: Path) -> tuple[list[str], list[list[str]]]:
    """Independent parse: the names row and the data rows of an MT Manager export, cells as written."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("//")]
    return lines[0].split("\t"), [ln.split("\t") for ln in lines[1:]]


@pytest.mark.parametrize("name", [os.path.relpath(p, OPENSENSE) for p in XSENS_FILES] or ["(none)"])
def test_every_shared_xsens_file_reads(name: str) -> None:
    if name == "(none)":
        pytest.skip(f"no MT_*.txt files under {OPENSENSE}")
    path = OPENSENSE / name
    f = read_xsens(path)
    names, rows = raw_xsens(path)
    T = len(rows)
    raw_counter = np.array([int(r[0]) for r in rows])
    assert f.nframes == T and f.packet_counter.dtype == np.int64
    assert np.all(np.diff(f.packet_counter) > 0)
    np.testing.assert_array_equal(f.packet_counter % COUNTER_MODULUS, raw_counter)
    assert f.rate == 100.0  # '// Update Rate: 100.0Hz'
    assert f.header["Filter Profile"] == "human (46.1)"
    assert f.device_id == path.stem.split("_")[-1] and len(f.device_id) == 8
    assert set(f.columns) == set(names) - {"PacketCounter"}
    assert np.isnan(f.columns["SampleTimeFine"]).all()  # exported but empty in these files
    acc = f.acc()
    assert acc is not None and acc.shape == (T, 3)
    np.testing.assert_array_equal(acc[:, 2], [float(r[names.index("Acc_Z")]) for r in rows])
    gyr = f.gyr()
    if "Gyr_X" in names:  # xsens_gyro_test: acc, gyr, mag, matrix
        assert gyr is not None and gyr.shape == (T, 3) and f.mag() is not None and f.mag().shape == (T, 3)
    else:  # xsens_raw_trial009: acc and matrix only
        assert gyr is None and f.mag() is None
    q = f.quat()
    assert q is not None and q.shape == (T, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-4)
    # the matrix maps the sensor frame to the Xsens earth frame (Z up): at rest R @ acc is +g along Z
    R = f.matrix()
    g = np.einsum("tij,tj->ti", R[:50], acc[:50]).mean(axis=0)
    np.testing.assert_allclose(g, [0.0, 0.0, 9.81], atol=0.2)
    np.testing.assert_allclose(rot.matrix_from_quat(q[:50]), R[:50], atol=1e-5)


def imu_mappings() -> dict[str, str]:
    root = ET.parse(TRIAL009 / "myIMUMappings.xml").getroot()
    return {s.get("name").lstrip("_"): s.findtext("name_in_model") for s in root.iter("ExperimentalSensor")}


def test_xsens_matrix_to_quaternion_equals_opensense() -> None:
    """walking_orientations.sto is OpenSense's reading of the same trial (xsens_raw_trial009, 2432 samples)."""
    need(TRIAL009 / "myIMUMappings.xml", OPENSENSE / "walking_orientations.sto")
    sto = read_sto(OPENSENSE / "walking_orientations.sto")
    names = imu_mappings()
    assert len(names) == 8
    for dev, label in names.items():
        f = read_xsens(next(TRIAL009.glob(f"MT_*_{dev}.txt")))
        q = f.quat()[: sto.time.shape[0]]
        ref = sto.column(label)
        err = np.minimum(np.abs(q - ref).max(axis=1), np.abs(q + ref).max(axis=1))  # q and -q: one rotation
        assert err.max() < QUAT_TOL, label
        # the transposed reading of Mat[i][j] would be far off
        qt = rot.quat_from_matrix(np.swapaxes(f.matrix(), 1, 2))[: sto.time.shape[0]]
        assert np.minimum(np.abs(qt - ref).max(axis=1), np.abs(qt + ref).max(axis=1)).max() > 0.1


def test_xsens_alignment_of_trial009() -> None:
    """The eight files start at packet 472 and stop at different packets (2432 to 2505 rows)."""
    paths = sorted(TRIAL009.glob("MT_*.txt"))
    if len(paths) < 2:
        pytest.skip(f"no Xsens files in {TRIAL009}")
    files = [read_xsens(p) for p in paths]
    counter, rows = align_xsens(files)
    raw = [np.array([int(r[0]) for r in raw_xsens(p)[1]]) for p in paths]
    lo, hi = min(int(c[0]) for c in raw), max(int(c[-1]) for c in raw)
    np.testing.assert_array_equal(counter, np.arange(lo, hi + 1))
    for c, r, f in zip(raw, rows, files):
        have = r >= 0
        np.testing.assert_array_equal(counter[have], c)  # each file's packets, in order, where it has them
        np.testing.assert_array_equal(r[have], np.arange(len(c)))
        assert not have[counter > c[-1]].any()
        assert f.columns["Acc_X"][r[have]].shape == c.shape
    # the two files of xsens_gyro_test: one recording (same master, same packets)
    pair = sorted(GYRO_TEST.glob("MT_*.txt"))
    if len(pair) == 2:
        a, b = (read_xsens(p) for p in pair)
        counter, (ra, rb) = align_xsens([a, b])
        assert a.packet_counter[0] == b.packet_counter[0] == 3583
        np.testing.assert_array_equal(counter, a.packet_counter)
        np.testing.assert_array_equal(ra, np.arange(a.nframes))
        np.testing.assert_array_equal(rb, np.arange(b.nframes))


def test_xsens_sources_in_a_mapping(tmp_path: Path) -> None:
    need(TRIAL009 / "myIMUMappings.xml", OPENSENSE / "walking_orientations.sto")
    names = imu_mappings()
    devs = ["00B421E6", "00B4227D"]  # the shortest (2432 rows) and the longest (2505 rows) file
    text = ""
    for dev in devs:
        p = next(TRIAL009.glob(f"MT_*_{dev}.txt"))
        text += f"""
[[sources]]
file = {toml_str(p)}
format = "xsens"
[[sources.channels]]
sensor = "{names[dev]}_acc"
columns = ["Acc_X", "Acc_Y", "Acc_Z"]
unit = "m/s^2"
[[sources.channels]]
sensor = "{names[dev]}"
columns = ["Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3"]
unit = "1"
"""
    rec = read_mapping(write(tmp_path / "xsens.map.toml", text))
    # time = (packet - first packet) / 100 Hz, on the union of the two files' packets
    assert rec.nframes == 2505
    np.testing.assert_allclose(rec.time, np.arange(2505) / 100.0, rtol=0, atol=1e-12)
    short = rec.select(f"{names[devs[0]]}_acc", XYZ)
    assert not np.isnan(short[:2432]).any() and np.isnan(short[2432:]).all()
    assert not np.isnan(rec.select(f"{names[devs[1]]}_acc", XYZ)).any()
    sto = read_sto(OPENSENSE / "walking_orientations.sto")
    for dev in devs:
        q = rec.select(names[dev], ["qw", "qx", "qy", "qz"])[:2432]
        ref = sto.column(names[dev])
        assert np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1)).max() < QUAT_TOL
    np.testing.assert_allclose(rec.time[:2432], sto.time, rtol=0, atol=1e-9)


XSENS_HEAD = "// Start Time: Unknown\n// Update Rate: {rate}Hz\n// Filter Profile: human (46.1)\n"
XSENS_NAMES = "PacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z\tQuat_q0\tQuat_q1\tQuat_q2\tQuat_q3\n"


def synthetic_xsens(path: Path, counters: list[int], rate: float | None = 100.0, name: str = "") -> Path:
    head = XSENS_HEAD.format(rate=rate) if rate is not None else "// Filter Profile: human (46.1)\n"
    body = "".join(f"{c:05d}\t\t{i}.5\t0\t9.81\t1\t0\t0\t0\n" for i, c in enumerate(counters))
    return write(path, head + XSENS_NAMES + body)


def test_xsens_wrapped_counter_and_dropped_packet(tmp_path: Path) -> None:
    # device A: wraps at 65536 and drops packet 2 (after the wrap); device B: complete, starts one packet later
    a = synthetic_xsens(tmp_path / "MT_0123_000_00B40001.txt", [65533, 65534, 65535, 0, 1, 3, 4])
    b = synthetic_xsens(tmp_path / "MT_0123_000_00B40002.txt", [65534, 65535, 0, 1, 2, 3, 4, 5])
    fa, fb = read_xsens(a), read_xsens(b)
    np.testing.assert_array_equal(fa.packet_counter, [65533, 65534, 65535, 65536, 65537, 65539, 65540])
    assert fa.device_id == "00B40001" and fa.rate == 100.0
    assert np.isnan(fa.columns["SampleTimeFine"]).all()
    np.testing.assert_array_equal(fa.time(), [0, 0.01, 0.02, 0.03, 0.04, 0.06, 0.07])  # the gap stays in time
    counter, (ra, rb) = align_xsens([fa, fb])
    np.testing.assert_array_equal(counter, np.arange(65533, 65542))
    np.testing.assert_array_equal(ra, [0, 1, 2, 3, 4, -1, 5, 6, -1])  # A has no packet 2 (65538) nor 5 (65541)
    np.testing.assert_array_equal(rb, [-1, 0, 1, 2, 3, 4, 5, 6, 7])  # B starts at 65534
    # files on either side of the wrap: B's counter unwrapped alone starts at 0; alignment brings it to 65536
    c = synthetic_xsens(tmp_path / "MT_0123_000_00B40003.txt", [0, 1, 2])
    counter, (ra, rc) = align_xsens([fa, read_xsens(c)])
    np.testing.assert_array_equal(counter[rc >= 0], [65536, 65537, 65538])
    # through a mapping: a NaN row where A dropped its packet, the union timeline from the first packet
    m = write(tmp_path / "wrap.map.toml", """
[[sources]]
file = "MT_0123_000_00B40001.txt"
format = "xsens"
[[sources.channels]]
sensor = "a_acc"
columns = ["Acc_X", "Acc_Y", "Acc_Z"]
unit = "m/s^2"
[[sources]]
file = "MT_0123_000_00B40002.txt"
format = "xsens"
[[sources.channels]]
sensor = "b_acc"
columns = ["Acc_X", "Acc_Y", "Acc_Z"]
unit = "g"
""")
    rec = read_mapping(m)
    np.testing.assert_allclose(rec.time, np.arange(9) / 100.0, rtol=0, atol=1e-12)
    ax = rec.values[:, rec.column_index("a_acc.x")]
    np.testing.assert_array_equal(ax, [0.5, 1.5, 2.5, 3.5, 4.5, np.nan, 5.5, 6.5, np.nan])
    bx = rec.values[:, rec.column_index("b_acc.z")]
    assert np.isnan(bx[0]) and bx[1] == 9.81 * 9.80665


def test_xsens_header_without_rate_newer_export_and_euler(tmp_path: Path) -> None:
    # MT Manager 2022 style: indented header with a DeviceId line, no update rate, NaN cells, Euler angles
    text = ("// General information:\n//  MT Manager version: 2022.2.0\n// Device information:\n"
            "//  DeviceId: 00B42D4F\n// Device settings:\n//  Filter Profile: human(46.1)\n"
            "PacketCounter\tSampleTimeFine\tAcc_X\tAcc_Y\tAcc_Z\tRoll\tPitch\tYaw\n"
            "51400\tNaN\t0.07\t-0.01\t9.98\t30.0\t-20.0\t-137.5\n"
            "51401\tNaN\t0.06\t-0.02\t9.97\t-170.0\t85.0\t10.0\n")
    p = write(tmp_path / "export.txt", text)
    f = read_xsens(p)
    assert f.rate is None and f.device_id == "00B42D4F"
    assert np.isnan(f.columns["SampleTimeFine"]).all()
    R = [rot.elementary(2, math.radians(y)) @ rot.elementary(1, math.radians(pt)) @ rot.elementary(0, math.radians(r))
         for r, pt, y in ((30.0, -20.0, -137.5), (-170.0, 85.0, 10.0))]
    np.testing.assert_allclose(rot.matrix_from_quat(f.quat()), R, atol=1e-12)
    np.testing.assert_allclose(euler_zyx_to_quat(np.zeros((1, 3))), [[1, 0, 0, 0]])
    m = write(tmp_path / "norate.map.toml", '[[sources]]\nfile = "export.txt"\nformat = "xsens"\n'
              '[[sources.channels]]\nsensor = "o"\ncolumns = ["Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3"]\n'
              'unit = "1"\n')
    with pytest.raises(SpecError, match=r"sources\[0\]\.rate: .*states no update rate"):
        read_mapping(m)
    m.write_text(m.read_text().replace('format = "xsens"', 'format = "xsens"\nrate = 60.0'))
    rec = read_mapping(m)
    np.testing.assert_array_equal(rec.time, [0.0, 1 / 60])
    np.testing.assert_allclose(rec.values, f.quat())


def test_xsens_careful_parse_equals_fast_parse(tmp_path: Path) -> None:
    """A '//' line inside the body sends the reader to its line-by-line path: same result."""
    if not XSENS_FILES:
        pytest.skip(f"no MT_*.txt files under {OPENSENSE}")
    src = Path(XSENS_FILES[0])
    lines = src.read_text().split("\n")
    lines.insert(20, "// a note")
    fast, slow = read_xsens(src), read_xsens(write(tmp_path / src.name, "\n".join(lines)))
    np.testing.assert_array_equal(fast.packet_counter, slow.packet_counter)
    assert fast.columns.keys() == slow.columns.keys()
    for k in fast.columns:
        np.testing.assert_array_equal(fast.columns[k], slow.columns[k])


# --------------------------------------------------------------------------------------------- sto


def test_opensense_orientations_through_a_mapping(tmp_path: Path) -> None:
    sto_path = OPENSENSE / "walking_orientations.sto"
    need(sto_path)
    m = write(tmp_path / "ori.map.toml", f"""
[[sources]]
file = {toml_str(sto_path)}
format = "sto"
time_offset = 0.0
[[sources.channels]]
sensor = "pelvis_imu"
columns = "pelvis_imu"
unit = "1"
[[sources.channels]]
sensor = "tibia_r"
columns = ["tibia_r_imu"]
unit = "1"
""")
    rec = read_mapping(m)
    sto = read_sto(sto_path)
    assert rec.columns == ("pelvis_imu.qw", "pelvis_imu.qx", "pelvis_imu.qy", "pelvis_imu.qz",
                           "tibia_r.qw", "tibia_r.qx", "tibia_r.qy", "tibia_r.qz")
    assert rec.values.shape == (2432, 8)
    np.testing.assert_array_equal(rec.time, sto.time)
    np.testing.assert_array_equal(rec.select("pelvis_imu", ["qw", "qx", "qy", "qz"]), sto.column("pelvis_imu"))
    np.testing.assert_array_equal(rec.select("tibia_r", ["qw", "qx", "qy", "qz"]), sto.column("tibia_r_imu"))


def test_scalar_sto_columns(tmp_path: Path) -> None:
    write(tmp_path / "ik.mot", "Coordinates\nversion=1\nnRows=2\nnColumns=3\ninDegrees=yes\nendheader\n"
          "time\tknee_angle_r\tpelvis_tx\n0.0\t90.0\t0.5\n0.01\t45.0\t0.6\n")
    m = write(tmp_path / "ik.map.toml", '[[sources]]\nfile = "ik.mot"\nformat = "sto"\ntime_offset = 2\n'
              '[[sources.channels]]\nsensor = "knee"\ncolumns = ["knee_angle_r"]\nunit = "deg"\n'
              '[[sources.channels]]\nsensor = "pel"\ncolumns = ["pelvis_tx"]\ncomponents = ["tx"]\nunit = "m"\n')
    rec = read_mapping(m)
    assert rec.columns == ("knee.angle", "pel.tx")
    np.testing.assert_array_equal(rec.time, [2.0, 2.01])
    np.testing.assert_array_equal(rec.values, [[math.pi / 2, 0.5], [math.pi / 4, 0.6]])
    m.write_text(m.read_text().replace('unit = "deg"', 'unit = "rad"'))
    with pytest.raises(SpecError, match=r"sources\[0\]\.channels\[0\]\.unit: .*inDegrees=yes"):
        read_mapping(m)


# --------------------------------------------------------------------------------------------- errors

DATA_CSV = "t,a_x,a_y,a_z,g\n0.0,1,2,3,4\n0.1,1,2,3,4\n0.2,1,2,3,4\n"
GOOD = """[[sources]]
file = "d.csv"
time = "t"
[[sources.channels]]
sensor = "acc"
columns = ["a_x", "a_y", "a_z"]
unit = "m/s^2"
"""


def _sub(old: str, new: str) -> str:
    assert old in GOOD
    return GOOD.replace(old, new, 1)


# (mapping text, data text or None for DATA_CSV, whose path starts the message: "map" | "data", fragments)
ERRORS = {
    "unknown unit": (_sub('"m/s^2"', '"mph"'), None, "map",
                     ["sources[0].channels[0].unit: unknown unit 'mph'", "expected one of m, mm"]),
    "unit typo": (_sub('"m/s^2"', '"m/s2"'), None, "map", ["unit: unknown unit 'm/s2'", "did you mean 'm/s^2'"]),
    "missing unit": (_sub('unit = "m/s^2"\n', ""), None, "map", ["sources[0].channels[0].unit: is required"]),
    "unknown top key": ("source = 1\n" + GOOD, None, "map", ["source: unknown key", "did you mean 'sources'"]),
    "unknown source key": (_sub('time = "t"', 'time = "t"\nrat = 3'), None, "map",
                           ["sources[0].rat: unknown key in a source", "did you mean 'rate'"]),
    "unknown channel key": (_sub('unit = "m/s^2"', 'unit = "m/s^2"\naxis = ["x", "y", "z"]'), None, "map",
                            ["sources[0].channels[0].axis: unknown key in a channel", "did you mean 'axes'"]),
    "no sources": ("", None, "map", ["sources: is required"]),
    "no channels": ("[[sources]]\nfile = \"d.csv\"\nrate = 1\n", None, "map", ["sources[0].channels: is required"]),
    "missing file": (_sub('"d.csv"', '"nope.csv"'), None, "map", ["sources[0].file: no such file", "nope.csv"]),
    "missing column": (_sub('"a_y"', '"a_q"'), None, "map",
                       ["sources[0].channels[0].columns[1]: no column 'a_q' in", "did you mean 'a_z', 'a_y', 'a_x'?",
                        "its columns: 't', 'a_x', 'a_y', 'a_z', 'g'"]),
    "missing time column": (_sub('time = "t"', 'time = "time"'), None, "map",
                            ["sources[0].time: no column 'time' in", "its columns: 't', 'a_x'"]),
    "header is a comment": (GOOD, "# exported\n" + DATA_CSV, "map",
                            ["sources[0].time: no column 't'", "(line 1) starts with '#'", 'comment = "#"']),
    "not a number": (GOOD, DATA_CSV.replace("0.1,1,2,3", "0.1,abc,2,3"), "data",
                     ["line 3, column 2 ('a_x'): not a number: 'abc'"]),
    "not a number, later column": (GOOD, DATA_CSV.replace("0.2,1,2,3,4", "0.2,1,2,3x,4"), "data",
                                   ["line 4, column 4 ('a_z'): not a number: '3x'"]),
    "time not increasing": (GOOD, DATA_CSV.replace("0.2,", "0.05,"), "data",
                            ["line 4, column 1 ('t', the time): time 0.05 is not after 0.1 (line 3)"]),
    "time missing": (GOOD, DATA_CSV.replace("0.2,", ","), "data",
                     ["line 4, column 1 ('t', the time): time is missing"]),
    "row length": (GOOD, DATA_CSV.replace("0.1,1,2,3,4", "0.1,1,2,3"), "data",
                   ["line 3: 4 cells, expected 5 (as in the header, line 1)"]),
    "no data rows": (GOOD, "t,a_x,a_y,a_z\n", "data", ["no data rows after the header (line 1)"]),
    "axes not a permutation": (_sub('unit = "m/s^2"', 'unit = "m/s^2"\naxes = ["x", "-x", "z"]'), None, "map",
                               ["sources[0].channels[0].axes: ", "not a permutation of x, y, z"]),
    "axes bad entry": (_sub('unit = "m/s^2"', 'unit = "m/s^2"\naxes = ["x", "w", "z"]'), None, "map",
                       ["sources[0].channels[0].axes[1]: must be one of x, y, z"]),
    "axes wrong length": (_sub('unit = "m/s^2"', 'unit = "m/s^2"\naxes = ["x", "y"]'), None, "map",
                          ["channels[0].axes: must be a list of 3 signed axes"]),
    "axes on 1 column": (_sub('columns = ["a_x", "a_y", "a_z"]', 'columns = ["g"]').replace(
        'unit = "m/s^2"', 'unit = "m/s^2"\naxes = ["x", "y", "z"]'), None, "map",
        ["sources[0].channels[0].axes: axes apply to 3-column (vector) channels only"]),
    "4 columns, not unitless": (_sub('["a_x", "a_y", "a_z"]', '["a_x", "a_y", "a_z", "g"]'), None, "map",
                                ["sources[0].channels[0].unit: a 4-column channel is a quaternion", "components"]),
    "2 columns": (_sub('["a_x", "a_y", "a_z"]', '["a_x", "a_y"]'), None, "map",
                  ["sources[0].channels[0].columns: 2 columns: the component names cannot be inferred"]),
    "components count": (_sub('unit = "m/s^2"', 'unit = "m/s^2"\ncomponents = ["x", "y"]'), None, "map",
                         ["sources[0].channels[0].components: 2 names for 3 column(s)"]),
    "rate and time": (_sub('time = "t"', 'time = "t"\nrate = 100'), None, "map",
                      ["sources[0]: give exactly one of rate", "both are given"]),
    "neither rate nor time": (_sub('time = "t"\n', ""), None, "map", ["sources[0]: give exactly one", "neither"]),
    "bad rate": (_sub('time = "t"', 'rate = -5'), None, "map", ["sources[0].rate: must be > 0, got -5"]),
    "bad offset": (_sub('time = "t"', 'time = "t"\ntime_offset = "1s"'), None, "map",
                   ["sources[0].time_offset: must be a finite number, got '1s'"]),
    "unknown format": (_sub('time = "t"', 'time = "t"\nformat = "xls"'), None, "map",
                       ["sources[0].format: unknown format 'xls'", "csv, xsens, sto"]),
    "sensor with a dot": (_sub('sensor = "acc"', 'sensor = "imu.acc"'), None, "map",
                          ["sources[0].channels[0].sensor: 'imu.acc' must not contain dots"]),
    "duplicate output": (GOOD + '[[sources.channels]]\nsensor = "acc"\ncolumns = ["g", "g", "g"]\nunit = "g"\n',
                         None, "map",
                         ["sources[0].channels[1]: column 'acc.x' is also produced by sources[0].channels[0]"]),
    "duplicate output across sources": (GOOD + GOOD, None, "map",
                                        ["sources[1].channels[0]: column 'acc.x' is also produced by sources[0]."
                                         + "channels[0]"]),
    "ambiguous column": (GOOD, DATA_CSV.replace("a_z,g", "a_z,a_x"), "map",
                         ["sources[0].channels[0].columns[0]: column 'a_x' is in the header of",
                          "2 times (columns 2, 5"]),
    "invalid toml": (GOOD + "unit = = 3\n", None, "map", ["invalid TOML"]),
    "time for xsens": (_sub('time = "t"', 'time = "t"\nformat = "xsens"'), None, "map",
                       ["sources[0].time: not allowed for format 'xsens' (xsens times are the packet counter"]),
    "comment for sto": (_sub('time = "t"', 'comment = "#"\nformat = "sto"'), None, "map",
                        ["sources[0].comment: not allowed for format 'sto'"]),
    "channels not tables": (_sub('[[sources.channels]]\nsensor = "acc"\ncolumns = ["a_x", "a_y", "a_z"]\n'
                                 'unit = "m/s^2"\n', 'channels = ["acc"]\n'), None, "map",
                            ["sources[0].channels[0]: must be a table"]),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_errors_are_one_line_and_name_the_file_and_field(tmp_path: Path, case: str) -> None:
    mapping, data, who, fragments = ERRORS[case]
    csv_path = write(tmp_path / "d.csv", DATA_CSV if data is None else data)
    map_path = write(tmp_path / "bad.map.toml", mapping)
    with pytest.raises(SpecError) as info:
        read_mapping(map_path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{map_path if who == 'map' else csv_path}: "), msg
    for frag in fragments:
        assert frag in msg, msg


def test_mapping_file_missing(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match=r"nothere\.map\.toml: no such mapping file"):
        read_mapping(tmp_path / "nothere.map.toml")


def _xsens_error(tmp_path: Path, body: str) -> str:
    p = write(tmp_path / "MT_x.txt", XSENS_HEAD.format(rate=100.0) + XSENS_NAMES + body)
    with pytest.raises(SpecError) as info:
        read_xsens(p)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{p}: "), msg
    return msg


XSENS_ROW = "\t\t0.5\t0\t9.81\t1\t0\t0\t0\n"


@pytest.mark.parametrize("body, fragments", [
    ("00001" + XSENS_ROW + "00002" + XSENS_ROW.replace("9.81", "9,81"),
     ["line 6, column 5 ('Acc_Z'): not a number: '9,81'"]),
    ("00001" + XSENS_ROW + "00003" + XSENS_ROW + "00002" + XSENS_ROW,
     ["line 7, column 'PacketCounter': packet 2 goes back from 3"]),
    ("00001" + XSENS_ROW + "00001" + XSENS_ROW, ["line 6, column 'PacketCounter': packet 1 repeats (line 5)"]),
    ("00001" + XSENS_ROW + XSENS_ROW, ["line 6, column 'PacketCounter': empty is not a packet counter"]),
    ("00001" + XSENS_ROW + "70000" + XSENS_ROW, ["line 6, column 'PacketCounter': 70000.0 is not a packet counter"]),
    ("00001" + XSENS_ROW + "00002\t\t0.5\t0\n", ["line 6: 4 cells, expected 9"]),
    ("", ["no data rows after the column names (line 4)"]),
])
def test_xsens_errors(tmp_path: Path, body: str, fragments: list[str]) -> None:
    msg = _xsens_error(tmp_path, body)
    for frag in fragments:
        assert frag in msg, msg


def test_xsens_structural_errors(tmp_path: Path) -> None:
    p = write(tmp_path / "MT_y.txt", "// Update Rate: 100.0Hz\nAcc_X\tAcc_Y\n1\t2\n")
    with pytest.raises(SpecError, match=r"^.*MT_y\.txt: line 2: no 'PacketCounter' column"):
        read_xsens(p)
    p = write(tmp_path / "MT_z.txt", "// Update Rate: fast\nPacketCounter\tAcc_X\n1\t2\n")
    with pytest.raises(SpecError, match=r"MT_z\.txt: line 1: Update Rate: 'fast' is not a rate in Hz"):
        read_xsens(p)
    with pytest.raises(SpecError, match=r"MT_none\.txt: no such Xsens file"):
        read_xsens(tmp_path / "MT_none.txt")


def test_xsens_and_sto_mapping_errors(tmp_path: Path) -> None:
    synthetic_xsens(tmp_path / "MT_0123_000_00B40001.txt", [1, 2, 3])
    m = write(tmp_path / "x.map.toml", '[[sources]]\nfile = "MT_0123_000_00B40001.txt"\nformat = "xsens"\n'
              '[[sources.channels]]\nsensor = "g"\ncolumns = ["Gyr_X", "Gyr_Y", "Gyr_Z"]\nunit = "rad/s"\n')
    with pytest.raises(SpecError) as info:
        read_mapping(m)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{m}: sources[0].channels[0].columns[0]: no column 'Gyr_X'")
    assert "its columns: 'SampleTimeFine', 'Acc_X', 'Acc_Y', 'Acc_Z', 'Quat_q0'" in msg
    sto = OPENSENSE / "walking_orientations.sto"
    need(sto)
    for columns, unit, fragment in (
        ('["pelvis_imu", "torso_imu"]', "1", "sources[0].channels[0].columns: "),
        ('"pelvs_imu"', "1", "sources[0].channels[0].columns: no column 'pelvs_imu'"),
        ('"pelvis_imu"', "deg", "sources[0].channels[0].unit: quaternion cells are unitless"),
    ):
        m = write(tmp_path / "s.map.toml", f'[[sources]]\nfile = {toml_str(sto)}\nformat = "sto"\n'
                  f'[[sources.channels]]\nsensor = "p"\ncolumns = {columns}\nunit = "{unit}"\n')
        with pytest.raises(SpecError) as info:
            read_mapping(m)
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(f"{m}: {fragment}"), msg
        if "pelvs_imu" in columns:
            assert "did you mean 'pelvis_imu'" in msg, msg


# ------------------------------------------------------------------ through kinefuse estimate (the lead's)


def test_estimate_through_a_mapping_equals_the_native_csv(tmp_path):
    """A lab CSV (millimetres, its own column names, a '#' header) of simulated arm7 pose readings, read by
    ``kinefuse estimate arm7 trial.map.toml``, gives the estimate of the native recording."""
    import subprocess
    import sys

    from kinefuse.api import estimate
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=1.0, rate=50.0, seed=4))
    rec = sim.recording
    header, cols, chans = [], [], []
    for s in model.sensors:
        xyz = rec.select(s.name, ("x", "y", "z")) * 1000.0
        quat = rec.select(s.name, ("qw", "qx", "qy", "qz"))
        names_p = [f"{s.name.upper()}_P{a}" for a in "XYZ"]
        names_q = [f"{s.name.upper()}_Q{a}" for a in "WXYZ"]
        header += names_p + names_q
        cols += [xyz, quat]
        chans.append(f'[[sources.channels]]\nsensor = "{s.name}"\ncolumns = {names_p!r}\nunit = "mm"\n'
                     .replace("'", '"'))
        chans.append(f'[[sources.channels]]\nsensor = "{s.name}"\ncolumns = {names_q!r}\nunit = "1"\n'
                     .replace("'", '"'))
    data = np.concatenate(cols, axis=1)
    lines = ["# exported by the lab", "# second header line", ",".join(["t"] + header)]
    lines += [",".join([repr(float(t))] + [repr(float(v)) for v in row]) for t, row in zip(rec.time, data)]
    (tmp_path / "lab.csv").write_text("\n".join(lines) + "\n")
    mapping = ('[[sources]]\nfile = "lab.csv"\ntime = "t"\ncomment = "#"\n' + "\n".join(chans))
    (tmp_path / "trial.map.toml").write_text(mapping)
    ref = estimate(model, rec)
    via = estimate(model, tmp_path / "trial.map.toml")
    np.testing.assert_allclose(via.output.mean, ref.output.mean, atol=1e-9)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "arm7", str(tmp_path / "trial.map.toml"),
                           "--out", str(tmp_path / "est")], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr


def test_an_opensense_orientation_file_is_a_recording():
    from kinefuse.io.bind import read_recording

    path = DATA / "opensense_imu" / "walking_orientations.sto"
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    rec = read_recording(path)
    assert rec.sensor_names()[:2] == ("torso_imu", "pelvis_imu")
    assert rec.values.shape == (2432, 32)
    q = rec.values.reshape(2432, 8, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=2), 1.0, atol=1e-6)
