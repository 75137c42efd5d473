"""kinefuse against OpenSense (OpenSim 4.6's IMU inverse kinematics) on the shared walking trial (issue 6, item 5).

    python bench/accuracy_opensense.py [--method filter|smoother] [--window] [--calibration all|sensors|off]
                                       [--rotation-std RAD] [--heading-std RAD] [--noise RAD]
                                       [--config FILE] [--write-config FILE] [--out DIR] [option=value ...]

Data: ``opensense_imu/`` (8 Xsens IMUs, fused orientations at 100 Hz, the OpenSense tutorial's
``Rajagopal2015_opensense.osim``). What is run, as a user would:

1. The IMUs are attached by a ``--config`` file's ``[[sensors]]`` (orientation sensors named as the file's
   labels, ``<body>_imu`` on ``<body>``); the pelvis translations, which orientations cannot determine, are
   locked (``[model] locked``); ``[recording] lab_axes = ["x", "z", "-y"]`` turns the Z-up IMU earth frame into
   OpenSim's Y-up ground (OpenSense's ``sensor_to_opensim_rotations = -pi/2 0 0``); segment offsets are not
   estimated (``[priors] offset_std``: orientations do not depend on them).
2. The sensors' rotation and heading priors come from the calibration frame ``placement_orientations.sto``
   (the subject in the model's default pose; heading from the torso IMU's z axis, as OpenSense's
   ``imuPlacer_Setup.xml``): :func:`kinefuse.io.imu_placement.placed_sensor_tables`, with prior stds
   ``--rotation-std`` and ``--heading-std`` (the estimator refines them: calibration states). ``--write-config``
   writes that config (``docs/configs/opensense_walking.toml`` is its output) for ``kinefuse estimate``;
   ``--config`` uses a given one instead.
3. The whole trial (24.3 s) is estimated, and compared on OpenSense's window (10.5-17 s, 650 frames);
   ``--window`` estimates the window alone, as OpenSense did.

Prints per coordinate the RMS difference from OpenSense (deg), the same with the mean difference removed (the two
calibrations differ by constant offsets), the mean difference and kinefuse's mean posterior std; per IMU the
angle between the reading and the model's sensor orientation (mean and RMS over the window, deg), kinefuse's
beside OpenSense's ``walking_IK_osim46.mot_orientationErrors.sto``. OpenSense is a peer, not ground truth.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import tomli_w

from kinefuse.api import estimate, load_model
from kinefuse.io.bind import read_recording
from kinefuse.io.imu_placement import placed_sensor_tables
from kinefuse.io.recording import Recording
from kinefuse.io.sto import read_sto
from kinefuse.model.spec import read_toml

from common import option_value  # (bench/, the script's folder, is on sys.path)

DATA = Path(os.environ.get("KINEFUSE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")) / "opensense_imu"
MODEL = "Rajagopal2015_opensense.osim"
TRIAL = "walking_orientations.sto"
CALIBRATION = "placement_orientations.sto"
REFERENCE = "walking_IK_osim46.mot"
ERRORS = "walking_IK_osim46.mot_orientationErrors.sto"
LAB_AXES = ["x", "z", "-y"]  # OpenSense's sensor_to_opensim_rotations = -pi/2 about x
LOCKED = ["pelvis_tx", "pelvis_ty", "pelvis_tz"]
BASE_IMU, BASE_HEADING_AXIS = "torso_imu", "z"  # imuPlacer_Setup.xml
WINDOW = (10.5, 17.0)  # imuInverseKinematics_Setup.xml
FLEXION = ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l")


def imu_tables(data: Path = DATA, noise: float = 0.05) -> list[dict]:
    """One orientation sensor per IMU of the trial, ``<body>_imu`` on ``<body>`` (OpenSense's naming)."""
    names = read_recording(data / TRIAL).sensor_names()
    return [{"name": n, "type": "orientation", "segment": n.removesuffix("_imu"), "noise": float(noise)}
            for n in names]


ESTIMATION = {"jerk_std": 1000.0, "outlier_probability": 0.0}  # walking at 100 Hz; no gate (see docs/imu_opensense.md)


def opensense_config(data: Path = DATA, rotation_std: float = 0.0, heading_std: float = 0.1, noise: float = 0.05,
                     estimation: dict | None = None) -> dict:
    """The ``--config`` table of the run (see the module docstring), sensors placed from the calibration frame;
    ``estimation`` overrides :data:`ESTIMATION`."""
    model = load_model(data / MODEL, sensors=imu_tables(data, noise), locked=LOCKED)
    calib = read_recording(data / CALIBRATION, LAB_AXES)
    sensors = placed_sensor_tables(model, calib, BASE_IMU, BASE_HEADING_AXIS, rotation_std=rotation_std,
                                   heading_std=heading_std)
    return {"model": {"locked": LOCKED}, "recording": {"lab_axes": LAB_AXES},
            "priors": {"offset_std": {"*": 0.0}}, "estimation": {**ESTIMATION, **(estimation or {})},
            "sensors": sensors}


def window_recording(path: Path, lab_axes, t0: float, t1: float) -> Recording:
    rec = read_recording(path, lab_axes)
    keep = (rec.time >= t0 - 1e-9) & (rec.time <= t1 + 1e-9)
    return Recording(rec.time[keep], rec.columns, rec.values[keep], rec.source)


def compare(res, data: Path = DATA) -> tuple[dict, dict]:
    """``(coordinates, imus)``: per OpenSense coordinate kinefuse estimates, ``(rms, offset-removed rms, mean
    difference, mean std)`` in deg over OpenSense's frames; per IMU ``(ours mean, ours rms, OpenSense mean,
    OpenSense rms)`` of the orientation error (deg) there."""
    ref = read_sto(data / REFERENCE)
    win = np.flatnonzero((res.time >= ref.time[0] - 1e-6) & (res.time <= ref.time[-1] + 1e-6))
    if len(win) == 0:
        raise SystemExit("the estimate does not overlap OpenSense's window")
    coords = {}
    for col in ref.columns:
        names = [n for n in res.names if n.endswith("." + col) and n.count(".") == 1]
        if not names:
            continue
        ours = np.degrees(res.value(names[0])[win])
        d = ours - np.interp(res.time[win], ref.time, ref.column(col))
        coords[col] = (float(np.sqrt(np.mean(d**2))), float(np.std(d)), float(np.mean(d)),
                       float(np.degrees(np.mean(res.std(names[0])[win]))))
    rec = window_recording(data / TRIAL, LAB_AXES, res.time[0], res.time[-1])
    names, err = res.orientation_errors(rec)
    theirs = read_sto(data / ERRORS)
    t_ref = theirs.time
    inside = (t_ref >= res.time[win][0] - 1e-6) & (t_ref <= res.time[win][-1] + 1e-6)
    imus = {}
    for i, n in enumerate(names):
        e = np.degrees(err[win, i])
        o = np.degrees(theirs.column(n)[inside]) if n in theirs.columns else np.full(1, np.nan)
        imus[n] = (float(np.mean(e)), float(np.sqrt(np.mean(e**2))), float(np.mean(o)), float(np.sqrt(np.mean(o**2))))
    return coords, imus


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="filter", choices=("filter", "smoother"))
    ap.add_argument("--window", action="store_true", help="estimate OpenSense's window (10.5-17 s) only")
    ap.add_argument("--calibration", default=None, choices=("all", "sensors", "off"))
    ap.add_argument("--rotation-std", type=float, default=0.0, help="prior std of the sensor rotations (rad; "
                                                                   "0: held at the placement)")
    ap.add_argument("--heading-std", type=float, default=0.1, help="prior std of the sensor headings (rad)")
    ap.add_argument("--noise", type=float, default=0.05, help="orientation reading noise std (rad)")
    ap.add_argument("--config", default=None, help="use this kinefuse --config file (instead of placing the "
                                                   "sensors here)")
    ap.add_argument("--write-config", default=None, help="write the config of the run to this file")
    ap.add_argument("--out", default=None, help="also write the result files here")
    ap.add_argument("options", nargs="*", help="[estimation] option=value pairs")
    a = ap.parse_intermixed_args(argv)
    if not DATA.is_dir():
        sys.exit(f"no shared data at {DATA} (set KINEFUSE_DATA)")
    overrides = {}
    for kv in a.options:
        key, _, val = kv.partition("=")
        overrides[key] = option_value(val)
    if a.config:
        table = read_toml(a.config, "config file")
        table.setdefault("estimation", {}).update(overrides)
    else:
        table = opensense_config(DATA, a.rotation_std, a.heading_std, a.noise, overrides)
    text = tomli_w.dumps(table)
    if a.write_config:
        Path(a.write_config).write_text(_CONFIG_HEADER + text)
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "config.toml"
        config.write_text(text)
        trial = window_recording(DATA / TRIAL, LAB_AXES, *WINDOW) if a.window else DATA / TRIAL
        res = estimate(DATA / MODEL, trial, method=a.method, config=config, calibration=a.calibration)
    if a.out:
        res.write(a.out)
    s = res.summary
    print(f"opensense walking: {len(res.time)} frames ({res.time[0]:.2f}-{res.time[-1]:.2f} s), "
          f"{s['frames_per_second']:.1f} frames/s, method {a.method}, calibration "
          f"{a.calibration or 'all'}, config {a.config or 'placed from ' + CALIBRATION}"
          + ("" if a.config else f" (rotation_std {a.rotation_std}, heading_std {a.heading_std}, noise {a.noise})"))
    print(f"  held at their prior: {len(s['unobservable'])} parameter combination(s); rejected readings: "
          f"{s['rejected'] or 'none'}; events: {len(s['events'])}; mean NIS per component "
          f"{s['consistency']['mean_nis_per_component']:.2f}")
    for e in s["events"][:3]:
        print(f"  event: {str(e)[:160]}")
    coords, imus = compare(res)
    print("coordinate: difference from OpenSense over its 650 frames (deg): RMS / offset removed / mean / "
          "kinefuse's mean std")
    for c, (rms, rms0, mean, std) in coords.items():
        print(f"  {c:18s} {rms:7.2f} {rms0:7.2f} {mean:7.2f} {std:7.2f}")
    flex = [coords[c][1] for c in FLEXION if c in coords]
    print(f"hip/knee/ankle flexion: max offset-removed RMS difference {max(flex):.2f} deg")
    print("IMU: orientation error (deg) over the window: kinefuse mean / RMS, OpenSense mean / RMS")
    for n, (m, r, om, orr) in imus.items():
        print(f"  {n:12s} {m:6.2f} {r:6.2f}   {om:6.2f} {orr:6.2f}")
    heads = {k: v for k, v in s["parameters"].items() if k.endswith(".heading")}
    print("headings (deg, last frame, estimate ± std): " + ", ".join(
        f"{k.split('.')[0]} {np.degrees(v['value']):.1f}±{np.degrees(v['std']):.1f}" for k, v in heads.items()))


_CONFIG_HEADER = """\
# kinefuse --config for the OpenSense walking trial (shared data opensense_imu/), written by
#   python bench/accuracy_opensense.py --write-config docs/configs/opensense_walking.toml
# The IMUs as orientation sensors on Rajagopal2015_opensense.osim; their rotation and heading priors are placed
# from the calibration frame placement_orientations.sto (the subject in the model's default pose; heading from
# torso_imu's z axis, as imuPlacer_Setup.xml) by kinefuse.io.imu_placement: rotation_std = 0 holds each sensor's
# rotation at that placement, heading_std = 0.1 lets each sensor's heading (about the vertical) be estimated.
# Run (paths of the shared data folder):
#   kinefuse estimate Rajagopal2015_opensense.osim walking_orientations.sto \\
#       --config docs/configs/opensense_walking.toml --method smoother --out out/opensense
# See docs/imu_opensense.md.
"""

if __name__ == "__main__":
    main()
