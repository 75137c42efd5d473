"""`kinefuse estimate` as a user runs it (a subprocess), and the Python API `kinefuse.api.estimate` / `Result`.

Checked against FORMATS.md ("Results", "Command line", "Recording (CSV)"): the files an estimate writes and
their names, units and keys; the same numbers from the API as from the command line; the calibration switch; a
user's own model end to end; bad input exiting 2 with one line naming the file (line, column or field) and no
traceback; non-finite readings taken as missing; output that stays clean when nothing is a terminal.

Recordings are short (3 s or 2 s at 50 Hz) to keep the file quick.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DURATION, RATE, SEED = 3.0, 50.0, 2
NFRAMES = int(round(DURATION * RATE))
ARM7_SENSORS = ("trunk_pose", "upperarm_pose", "forearm_pose", "hand_pose")
ARM7_COORDS = ("trunk.tx", "trunk.ty", "trunk.tz", "trunk.rx", "trunk.ry", "trunk.rz", "upperarm.rx",
               "upperarm.ry", "upperarm.rz", "forearm.flex", "forearm.pron", "hand.ry", "hand.rz")
PARAM_MARKERS = (".offset.", ".position.", ".rotation.", ".gain", ".bias", ".heading")

# The same BLAS threading in the subprocesses as in this process, so that the API and the CLI do the same
# arithmetic (multi-threaded BLAS reorders sums: differences of ~1e-11 in accelerations otherwise).
_ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
for _var in ("FORCE_COLOR", "PYTHONWARNINGS"):  # as a user's shell has them
    _ENV.pop(_var, None)


# ------------------------------------------------------------------------------------------------ helpers


def kinefuse(*args, cwd=None) -> subprocess.CompletedProcess:
    """Run ``python -m kinefuse ARGS`` with pipes (not a terminal) for stdin, stdout and stderr."""
    return subprocess.run([sys.executable, "-m", "kinefuse", *map(str, args)], capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, cwd=cwd, env=_ENV, timeout=300)


def ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc


def read_table(path: Path) -> tuple[list[str], np.ndarray]:
    """A CSV table as (header, float array); an empty cell is NaN."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], [r for r in rows[1:] if r]
    data = np.array([[float(c) if c.strip() else math.nan for c in r] for r in body], dtype=float)
    assert data.shape[1] == len(header), f"{path}: ragged rows"
    return header, data


def column(header: list[str], data: np.ndarray, name: str) -> np.ndarray:
    return data[:, header.index(name)]


def value_names(header: list[str]) -> list[str]:
    """The estimated quantities of a states.csv header (every column but time and the .std ones)."""
    return [c for c in header[1:] if not c.endswith(".std")]


def is_param(name: str) -> bool:
    return any(m in name for m in PARAM_MARKERS)


def write_lines(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    path.write_text("\n".join([",".join(header)] + [",".join(r) for r in rows]) + ("\n" if rows or header else ""))
    return path


def assert_bad_input(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    """Exit 2, no traceback, exactly one non-empty stderr line, containing every fragment; returns the line."""
    both = proc.stdout + proc.stderr
    assert "Traceback" not in both, both
    assert proc.returncode == 2, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one message line on stderr, got {lines!r}"
    msg = lines[0]
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in the message {msg!r}"
    return msg


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("estimate_cli")


@pytest.fixture(scope="module")
def sim(work) -> Path:
    """``kinefuse simulate arm7 --duration 3 --rate 50 --seed 2 --out D``."""
    out = work / "D"
    ok(kinefuse("simulate", "arm7", "--duration", DURATION, "--rate", RATE, "--seed", SEED, "--out", out))
    for f in ("recording.csv", "truth.csv", "model_true.toml"):
        assert (out / f).is_file(), f
    return out


@pytest.fixture(scope="module")
def est(work, sim):
    """``kinefuse estimate arm7 D/recording.csv --out E``: (the process, E)."""
    out = work / "E"
    proc = ok(kinefuse("estimate", "arm7", sim / "recording.csv", "--out", out))
    return proc, out


@pytest.fixture(scope="module")
def states(est):
    return read_table(est[1] / "states.csv")


@pytest.fixture(scope="module")
def summary(est) -> dict:
    return json.loads((est[1] / "summary.json").read_text())


@pytest.fixture(scope="module")
def short(work, sim) -> Path:
    """The simulated recording's first 2 s (100 frames)."""
    lines = (sim / "recording.csv").read_text().splitlines()
    p = work / "short.csv"
    p.write_text("\n".join(lines[:101]) + "\n")
    return p


@pytest.fixture(scope="module")
def rec(sim) -> tuple[list[str], list[list[str]]]:
    """The simulated recording's header and first 60 rows as strings, for making bad copies of it."""
    lines = (sim / "recording.csv").read_text().splitlines()
    return lines[0].split(","), [ln.split(",") for ln in lines[1:61]]


# ------------------------------------------------------------------------------------------------ 1. happy path


def test_estimate_exits_0_and_writes_the_three_files(est):
    _, out = est
    for f in ("states.csv", "results.nc", "summary.json"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f


def test_states_has_time_then_every_coordinate_with_std_vel_acc(states):
    header, data = states
    assert header[0] == "time"
    assert data.shape[0] == NFRAMES
    np.testing.assert_allclose(data[:, 0], np.arange(NFRAMES) / RATE, atol=1e-9)
    for c in ARM7_COORDS:
        for suffix in ("", ".std", ".vel", ".vel.std", ".acc", ".acc.std"):
            assert c + suffix in header, c + suffix
    # every column is a value or its .std, and each value has its .std
    names = value_names(header)
    assert len(header) == 1 + 2 * len(names)
    for n in names:
        assert n + ".std" in header, n
    assert len(set(header)) == len(header)


def test_states_has_estimated_offsets_and_sensor_parameters(states):
    header, _ = states
    for seg in ("upperarm", "forearm", "hand"):  # offset_std 0.03 in arm7
        for ax in "xyz":
            assert f"{seg}.offset.{ax}" in header and f"{seg}.offset.{ax}.std" in header
    for s in ("upperarm_pose", "forearm_pose", "hand_pose"):
        for ax in "xyz":
            for p in ("position", "rotation"):
                assert f"{s}.{p}.{ax}" in header and f"{s}.{p}.{ax}.std" in header
    # known exactly (prior std 0): not estimated, so not in the states
    assert not any(c.startswith("trunk.offset.") or c.startswith("trunk_pose.") for c in header)


def test_states_are_finite_and_stds_positive(states):
    header, data = states
    assert np.all(np.isfinite(data)), [h for h, ok_ in zip(header, np.all(np.isfinite(data), 0)) if not ok_]
    stds = np.array([c.endswith(".std") for c in header])
    assert np.all(data[:, stds] > 0), [h for h, pos in zip(header, np.all(data > 0, 0)) if h.endswith(".std") and not pos]


def test_states_names_match_truth(sim, states):
    header, data = states
    theader, tdata = read_table(sim / "truth.csv")
    assert theader[0] == "time"
    missing = [c for c in theader[1:] if c not in header]
    assert not missing, f"truth columns without an estimate: {missing}"
    assert not any(c.endswith(".std") for c in theader)
    assert set(value_names(header)) == set(theader[1:])
    np.testing.assert_allclose(data[:, 0], tdata[:, 0], atol=1e-9)


def test_estimates_track_the_truth_roughly(sim, states):
    """A gross check only (not of accuracy): after the first few frames the coordinates are within 0.25 rad /
    0.05 m of the truth."""
    header, data = states
    theader, tdata = read_table(sim / "truth.csv")
    for c in ARM7_COORDS:
        err = np.abs(column(header, data, c) - column(theader, tdata, c))[10:]
        assert err.max() < (0.05 if c.split(".")[1].startswith("t") else 0.25), (c, err.max())


def test_results_nc_opens_with_xarray(est, states):
    xr = pytest.importorskip("xarray")
    header, data = states
    names = value_names(header)
    with xr.open_dataset(est[1] / "results.nc", engine="h5netcdf") as ds:
        ds = ds.load()
    assert "time" in ds.dims and "quantity" in ds.dims
    assert ds.sizes["time"] == NFRAMES and ds.sizes["quantity"] == len(names)
    for var in ("value", "std"):
        assert var in ds.data_vars
        assert ds[var].dims == ("time", "quantity")
    quantities = [str(q) for q in ds["quantity"].values]
    assert quantities == names
    np.testing.assert_allclose(ds["time"].values, data[:, 0], atol=0)
    for n in ("trunk.tx", "upperarm.rx.vel", "hand_pose.position.x"):
        np.testing.assert_array_equal(ds["value"].sel(quantity=n).values, column(header, data, n))
        np.testing.assert_array_equal(ds["std"].sel(quantity=n).values, column(header, data, n + ".std"))
    assert ds["time"].attrs.get("units") == "s"

    # units per quantity: a variable along `quantity` named units/unit, or per-quantity attributes
    units = None
    for key in ("units", "unit"):
        if key in ds.variables and ds[key].dims == ("quantity",):
            units = dict(zip(quantities, (str(u) for u in ds[key].values)))
    assert units is not None, f"no per-quantity units in {list(ds.variables)} / {ds.attrs}"
    assert units["trunk.tx"] == "m"
    assert units["trunk.tx.vel"] == "m/s"
    assert units["trunk.tx.acc"] in ("m/s^2", "m/s²", "m/s2", "m s-2")
    assert units["upperarm.rx"] == "rad"
    assert units["upperarm.rx.vel"] == "rad/s"
    assert units["upperarm.rx.acc"] in ("rad/s^2", "rad/s²", "rad/s2", "rad s-2")
    assert units["forearm.flex"] == "rad"
    assert units["upperarm.offset.x"] == "m"
    assert units["hand_pose.position.z"] == "m"
    assert units["hand_pose.rotation.x"] == "rad"
    assert all(units[q] for q in quantities)


def test_summary_has_the_contract_keys(summary, states):
    header, data = states
    for key in ("frames", "frames_per_second", "residual_rms", "consistency", "parameters", "warnings"):
        assert key in summary, key
    assert summary["frames"] == NFRAMES
    assert isinstance(summary["frames_per_second"], (int, float)) and summary["frames_per_second"] > 0
    rms = summary["residual_rms"]
    assert isinstance(rms, dict)
    for s in ARM7_SENSORS:
        assert s in rms, (s, list(rms))
        assert isinstance(rms[s], float) and 0 < rms[s] < 0.05, (s, rms[s])  # metres, noise 2 mm
    assert isinstance(summary["consistency"], dict) and summary["consistency"]
    assert isinstance(summary["warnings"], list) and all(isinstance(w, str) for w in summary["warnings"])
    params = summary["parameters"]
    estimated = [n for n in value_names(header) if is_param(n)]
    assert sorted(params) == sorted(estimated)
    for n in estimated:
        assert set(params[n]) >= {"value", "std"}, n
        # the final estimate: the last row of the states
        assert params[n]["value"] == pytest.approx(column(header, data, n)[-1], abs=1e-12), n
        assert params[n]["std"] == pytest.approx(column(header, data, n + ".std")[-1], abs=1e-12), n
        assert params[n]["std"] > 0


def test_summary_warns_about_unobservable_combinations(summary, est):
    assert any("upperarm_pose.rotation.y" in w for w in summary["warnings"]), summary["warnings"]
    proc, _ = est
    assert any(ln.startswith("kinefuse: warning:") and "upperarm_pose.rotation.y" in ln
               for ln in proc.stderr.splitlines()), proc.stderr


def test_api_gives_the_same_states_as_the_cli(sim, states, tmp_path):
    from threadpoolctl import threadpool_limits

    from kinefuse.api import Result, estimate

    header, data = states
    with threadpool_limits(1):
        res = estimate("arm7", sim / "recording.csv")
    assert isinstance(res, Result)
    assert list(res.names) == value_names(header)
    np.testing.assert_array_equal(res.time, data[:, 0])
    for n in res.names:
        np.testing.assert_allclose(res.value(n), column(header, data, n), rtol=0, atol=1e-12, err_msg=n)
        np.testing.assert_allclose(res.std(n), column(header, data, n + ".std"), rtol=0, atol=1e-12, err_msg=n)
    assert res.summary["frames"] == NFRAMES
    assert any("upperarm_pose.rotation.y" in w for w in res.summary["warnings"])
    ds = res.dataset
    assert ds["value"].shape == (NFRAMES, len(res.names))
    # Result.write gives the same files as the command line
    written = res.write(tmp_path / "api")
    assert sorted(p.name for p in written) == ["results.nc", "states.csv", "summary.json"]
    h2, d2 = read_table(tmp_path / "api" / "states.csv")
    assert h2 == header
    np.testing.assert_allclose(d2, data, rtol=0, atol=1e-12)


def test_calibration_off_estimates_no_parameters(work, short):
    out = work / "E_off"
    ok(kinefuse("estimate", "arm7", short, "--calibration", "off", "--out", out))
    header, data = read_table(out / "states.csv")
    assert not [c for c in header if is_param(c)], [c for c in header if is_param(c)]
    for c in ARM7_COORDS:
        assert c in header and c + ".vel" in header and c + ".acc" in header
    assert np.all(np.isfinite(data))
    s = json.loads((out / "summary.json").read_text())
    assert s["parameters"] == {}
    assert not any("upperarm_pose.rotation.y" in w for w in s["warnings"])


def test_calibration_sensors_estimates_sensor_parameters_but_no_offsets(work, short):
    out = work / "E_sensors"
    ok(kinefuse("estimate", "arm7", short, "--calibration", "sensors", "--out", out))
    header, data = read_table(out / "states.csv")
    assert not [c for c in header if ".offset." in c]
    for s in ("upperarm_pose", "forearm_pose", "hand_pose"):
        assert f"{s}.position.x" in header and f"{s}.rotation.z.std" in header
    assert np.all(np.isfinite(data))
    s = json.loads((out / "summary.json").read_text())
    assert s["parameters"] and not [k for k in s["parameters"] if ".offset." in k]


USER_MODEL = """
[model]
name = "pendulum"

[[segments]]
name = "base"
parent = "world"
joint = "free"
offset = [0.0, 0.0, 1.0]
offset_std = 0.0
initial_std = [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]

[[segments]]
name = "link"
parent = "base"
joint = "hinge"
axis = [0.0, 1.0, 0.0]
offset = [0.0, 0.0, -0.1]
offset_std = 0.01
initial_std = 0.5

[[sensors]]
name = "b1"
type = "marker"
segment = "base"
position = [0.1, 0.0, 0.0]
position_std = 0.0
noise = 0.001

[[sensors]]
name = "b2"
type = "marker"
segment = "base"
position = [0.0, 0.1, 0.0]
position_std = 0.0
noise = 0.001

[[sensors]]
name = "b3"
type = "marker"
segment = "base"
position = [0.0, 0.0, 0.1]
position_std = 0.0
noise = 0.001

[[sensors]]
name = "l1"
type = "marker"
segment = "link"
position = [0.05, 0.0, -0.2]
position_std = 0.01
noise = 0.001

[[sensors]]
name = "l2"
type = "marker"
segment = "link"
position = [0.0, 0.04, -0.4]
position_std = 0.01
noise = 0.001

[[sensors]]
name = "gonio"
type = "goniometer"
joint = "link"
coord = "angle"
gain = 1.0
gain_std = 0.05
bias = 0.0
bias_std = 0.05
noise = 0.01
"""


def test_user_model_toml_simulated_and_estimated_end_to_end(work):
    model = work / "pendulum.toml"
    model.write_text(USER_MODEL)
    d, e = work / "P_sim", work / "P_est"
    ok(kinefuse("simulate", model, "--duration", 2, "--rate", 50, "--seed", 3, "--out", d))
    rheader, _ = read_table(d / "recording.csv")
    assert rheader == ["time"] + [f"{m}.{ax}" for m in ("b1", "b2", "b3", "l1", "l2") for ax in "xyz"] \
        + ["gonio.angle"]
    proc = ok(kinefuse("estimate", model, d / "recording.csv", "--out", e))
    assert len(proc.stdout.strip().splitlines()) == 1
    header, data = read_table(e / "states.csv")
    assert data.shape[0] == 100
    for c in ("base.tx", "base.ty", "base.tz", "base.rx", "base.ry", "base.rz", "link.angle"):
        for suffix in ("", ".std", ".vel", ".vel.std", ".acc", ".acc.std"):
            assert c + suffix in header, c + suffix
    for c in ("link.offset.x", "link.offset.z", "l1.position.x", "l2.position.z", "gonio.gain", "gonio.bias"):
        assert c in header and c + ".std" in header, c
    assert not [c for c in header if c.startswith(("b1.", "b2.", "b3.", "base.offset."))]
    assert np.all(np.isfinite(data))
    assert np.all(data[:, [c.endswith(".std") for c in header]] > 0)
    theader, tdata = read_table(d / "truth.csv")
    assert set(value_names(header)) == set(theader[1:])
    # the hinge angle is seen by markers and the goniometer: tracked to within a few hundredths of a radian
    err = np.abs(column(header, data, "link.angle") - column(theader, tdata, "link.angle"))[10:]
    assert err.max() < 0.05, err.max()
    s = json.loads((e / "summary.json").read_text())
    assert s["frames"] == 100
    assert isinstance(s.get("marker_rms"), float) and 0 < s["marker_rms"] < 0.01
    assert set(s["residual_rms"]) >= {"b1", "b2", "b3", "l1", "l2", "gonio"}
    assert {"gonio.gain", "gonio.bias", "link.offset.x"} <= set(s["parameters"])
    assert s["parameters"]["gonio.gain"]["value"] == pytest.approx(1.0, abs=0.2)


# ------------------------------------------------------------------------------------------------ 2. bad input
#
# Each case writes its input and gives the command's arguments, the fragments its one-line message must
# contain, and optionally a further check of the message. The commands fail fast (before estimating), so the
# module runs them all at once in a few parallel processes (`bad_runs`) and each test checks one.


def _drop(header, rows, name):
    i = header.index(name)
    return header[:i] + header[i + 1:], [r[:i] + r[i + 1:] for r in rows]


def _case_missing_column(work, sim, rec):
    header, rows = _drop(*rec, "forearm_pose.qz")
    p = write_lines(work / "missing_col.csv", header, rows)
    return ["arm7", p], ["missing_col.csv", "forearm_pose.qz"], None


def _case_extra_column(work, sim, rec):
    header, rows = rec
    p = write_lines(work / "extra_col.csv", header + ["elbow_gonio.angle"], [r + ["0.1"] for r in rows])
    return ["arm7", p], ["extra_col.csv", "elbow_gonio.angle"], None


def _suggests_hand_pose_x(msg):
    assert "hand_pose.x" in msg.replace("hand_poze.x", ""), msg  # the close match is named
    assert "mean" in msg or "close" in msg or "suggest" in msg, msg


def _case_misspelled_column(work, sim, rec):
    header, rows = rec
    p = write_lines(work / "misspelled.csv", ["hand_poze.x" if c == "hand_pose.x" else c for c in header], rows)
    return ["arm7", p], ["misspelled.csv", "hand_poze.x"], _suggests_hand_pose_x


def _case_all_column_faults(work, sim, rec):
    header, rows = _drop(*rec, "forearm_pose.qz")
    header = ["hand_poze.x" if c == "hand_pose.x" else c for c in header] + ["elbow_gonio.angle"]
    p = write_lines(work / "columns_all.csv", header, [r + ["0.1"] for r in rows])
    return ["arm7", p], ["columns_all.csv", "forearm_pose.qz", "elbow_gonio.angle", "hand_poze.x"], \
        _suggests_hand_pose_x


def _no_numpy_repr(msg):
    assert "np.float64" not in msg, f"numpy repr in the message (write the time as the user wrote it): {msg!r}"


def _case_non_monotonic_time(work, sim, rec):
    header, rows = rec
    rows = [list(r) for r in rows]
    rows[10][0] = rows[8][0]  # data row 10 is line 12 (the header is line 1)
    p = write_lines(work / "backwards.csv", header, rows)
    return ["arm7", p], ["backwards.csv", "line 12", "time"], _no_numpy_repr


def _time_case(cell):
    def case(work, sim, rec):
        header, rows = rec
        rows = [list(r) for r in rows]
        rows[10][0] = cell
        p = write_lines(work / f"time_{cell}.csv", header, rows)
        return ["arm7", p], [p.name, "line 12", "time"], None
    return case


def _case_empty_file(work, sim, rec):
    p = work / "empty.csv"
    p.write_text("")
    return ["arm7", p], ["empty.csv"], None


def _case_header_only(work, sim, rec):
    return ["arm7", write_lines(work / "header_only.csv", rec[0], [])], ["header_only.csv"], None


def _no_reading_case(fill):
    def case(work, sim, rec):
        header, rows = rec
        name = {"": "empty", "nan": "nan"}.get(fill, "nonfinite")
        cells = (lambda k: fill) if fill is not None else (lambda k: ["nan", "inf", "-inf", ""][k % 4])
        p = write_lines(work / f"no_readings_{name}.csv", header,
                        [[r[0]] + [cells(k) for k in range(len(r) - 1)] for r in rows])
        return ["arm7", p], [p.name, "reading"], None
    return case


def _case_no_such_recording(work, sim, rec):
    return ["arm7", work / "no_such_recording.csv"], ["no_such_recording.csv"], None


def _case_unknown_model(work, sim, rec):
    return ["arm8", sim / "recording.csv"], ["arm8", "arm7"], None  # names the built-ins


def _case_bogus_calibration(work, sim, rec):
    return ["arm7", sim / "recording.csv", "--calibration", "bogus"], ["--calibration", "bogus"], None


def _case_bogus_method(work, sim, rec):
    return ["arm7", sim / "recording.csv", "--method", "bogus"], ["--method", "bogus"], None


def _case_config_unknown_option(work, sim, rec):
    cfg = work / "unknown_option.toml"
    cfg.write_text("[estimation]\njerk_std = 50.0\nbogus_option = 3\n")
    return ["arm7", sim / "recording.csv", "--config", cfg], ["unknown_option.toml", "bogus_option"], None


def _case_config_invalid_toml(work, sim, rec):
    cfg = work / "invalid.toml"
    cfg.write_text("[estimation]\njerk_std = = 5\n")
    return ["arm7", sim / "recording.csv", "--config", cfg], ["invalid.toml", "line 2"], None


BAD_CASES = {
    "missing_column": _case_missing_column,
    "extra_column": _case_extra_column,
    "misspelled_column": _case_misspelled_column,
    "missing_extra_and_misspelled_columns": _case_all_column_faults,
    "non_monotonic_time": _case_non_monotonic_time,
    "nan_time": _time_case("nan"),
    "inf_time": _time_case("inf"),
    "empty_file": _case_empty_file,
    "header_only": _case_header_only,
    "every_reading_empty": _no_reading_case(""),
    "every_reading_nan_or_inf": _no_reading_case(None),
    "no_such_recording": _case_no_such_recording,
    "unknown_builtin_model": _case_unknown_model,
    "bogus_calibration": _case_bogus_calibration,
    "bogus_method": _case_bogus_method,
    "config_unknown_option": _case_config_unknown_option,
    "config_invalid_toml": _case_config_invalid_toml,
}


@pytest.fixture(scope="module")
def bad_runs(work, sim, rec):
    """Every case of BAD_CASES run (in parallel): name -> (process, fragments, check)."""
    from concurrent.futures import ThreadPoolExecutor

    d = work / "bad"
    d.mkdir()
    cases = {name: make(d, sim, rec) for name, make in BAD_CASES.items()}
    with ThreadPoolExecutor(max_workers=max(2, min(8, os.cpu_count() or 2))) as pool:
        futures = {name: pool.submit(kinefuse, "estimate", *args, "--out", d / f"out_{name}")
                   for name, (args, _, _) in cases.items()}
        return {name: (futures[name].result(), frags, check) for name, (_, frags, check) in cases.items()}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_exits_2_with_one_line_naming_it(bad_runs, case):
    proc, fragments, check = bad_runs[case]
    msg = assert_bad_input(proc, *fragments)
    assert proc.stdout.strip() == "", proc.stdout
    if check is not None:
        check(msg)


def test_api_raises_specerror_for_bad_input(work, rec):
    from kinefuse.api import estimate
    from kinefuse.model.spec import SpecError

    header, rows = _drop(*rec, "hand_pose.qw")
    p = write_lines(work / "api_missing.csv", header, rows)
    with pytest.raises(SpecError, match="hand_pose.qw"):
        estimate("arm7", p)
    with pytest.raises(SpecError, match="calibration"):
        estimate("arm7", p, calibration="bogus")


# ------------------------------------------------------------------------------------------------ 3. non-finite readings


def test_nan_and_inf_readings_are_missing(work, short):
    lines = short.read_text().splitlines()
    header = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    rng = np.random.default_rng(0)
    cells = ["nan", "inf", "-inf", "NaN", "", "Infinity"]
    for k, (i, j) in enumerate(zip(rng.integers(0, len(rows), 30), rng.integers(1, len(header), 30))):
        rows[i][j] = cells[k % len(cells)]
    hand = [j for j, c in enumerate(header) if c.startswith("hand_pose.")]
    gap = range(40, 70)  # the hand sensor missing for 0.6 s
    for i in gap:
        for j in hand:
            rows[i][j] = ""
    p = write_lines(work / "holes.csv", header, rows)
    out = work / "E_holes"
    proc = ok(kinefuse("estimate", "arm7", p, "--out", out))
    assert len(proc.stdout.strip().splitlines()) == 1
    h, data = read_table(out / "states.csv")
    assert data.shape[0] == 100
    assert np.all(np.isfinite(data))
    assert np.all(data[:, [c.endswith(".std") for c in h]] > 0)
    # without the hand sensor the wrist is unknown: its std grows in the gap and shrinks after it
    sd = column(h, data, "hand.rz.std")
    assert sd[gap[-1]] > 3 * sd[gap[0] - 1], (sd[gap[0] - 1], sd[gap[-1]])
    assert sd[-1] < sd[gap[-1]]


# ------------------------------------------------------------------------------------------------ 4. non-interactive output


def test_stdout_is_one_summary_line_and_stderr_only_warnings(est):
    """Pipes, not a terminal: the progress bar must leave nothing behind (no blank lines, no control codes)."""
    proc, _ = est
    out_lines = proc.stdout.splitlines()
    assert len(out_lines) == 1 and out_lines[0].strip(), repr(proc.stdout)
    assert str(NFRAMES) in out_lines[0]
    assert "\x1b" not in proc.stdout + proc.stderr and "\r" not in proc.stdout + proc.stderr
    bad = [ln for ln in proc.stderr.splitlines() if not ln.startswith("kinefuse: warning:")]
    assert not bad, f"stderr lines that are not warnings: {bad!r} (stderr {proc.stderr!r})"


def test_error_output_is_exactly_one_line(bad_runs):
    """FORMATS.md: exit 2 with a one-line message; nothing else on stderr (no blank line from a progress bar)."""
    for case in ("no_such_recording", "missing_column", "bogus_calibration"):
        proc = bad_runs[case][0]
        assert proc.returncode == 2
        assert proc.stdout == ""
        assert proc.stderr.count("\n") == 1 and proc.stderr.endswith("\n"), (case, proc.stderr)


def test_out_that_is_a_file_is_refused_before_any_work(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    for args in (["estimate", "arm7", str(tmp_path / "none.csv"), "--out", str(f)],
                 ["simulate", "arm7", "--duration", "1", "--rate", "10", "--out", str(f)]):
        p = subprocess.run([sys.executable, "-m", "kinefuse", *args], capture_output=True, text=True)
        assert p.returncode == 2
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "afile" in lines[0] and "not a folder" in lines[0], p.stderr


def test_many_unobservable_combinations_are_counted_on_stderr_and_listed_in_the_summary(tmp_path):
    sim = tmp_path / "fb"
    subprocess.run([sys.executable, "-m", "kinefuse", "simulate", "fullbody", "--duration", "1", "--rate", "20",
                    "--seed", "1", "--out", str(sim)], check=True, capture_output=True)
    out = tmp_path / "est"
    p = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "fullbody", str(sim / "recording.csv"),
                        "--out", str(out)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    n = len(summary["unobservable"])
    assert n > 3 and all(w in summary["warnings"] for w in summary["unobservable"])
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert all(ln.startswith("kinefuse: warning:") for ln in lines)
    assert sum(f"{n} combinations of parameters cannot be determined" in ln for ln in lines) == 1
    assert not any(w in ln for w in summary["unobservable"] for ln in lines)
