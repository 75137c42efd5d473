"""Joint angles of the ring_chain mechanical chain from IMUs and/or markers, against the optical segment orientations.

    python bench/accuracy_ring_chain.py [--imu rigid|nonrigid] [--sensors imu|imu-mag|imu-markers|markers|all]
        [--method filter|smoother] [--start S] [--duration S] [--skip S] [--time-offset S] [--by-time]
        [key=value ...]

The model is ``docs/models/ring_chain.toml`` (priors from arm.xml only), kept to the sensors of ``--sensors``:
``imu`` = accelerometers + gyroscopes, ``imu-mag`` adds the magnetometers, ``imu-markers`` = accelerometers,
gyroscopes and the 20 optical markers, ``markers`` = the markers alone, ``all`` = every sensor. The readings
come through a mapping file written to a temporary folder (FORMATS.md "Foreign recordings"): the IMU file at
40 Hz and ``omc.csv`` at 30 Hz keep their own clocks, and the estimator uses every reading at its own time.

Synchronisation: the IMU clock lags the optical one by ``--time-offset`` (default 0.015 s, added to the IMU
times). It was measured as the shift that best matches the gyroscope readings to the angular velocity of the
optical quaternions (``--find-time-offset`` prints that search; it uses the optical data, as a lab's
synchronisation step would).

Truth: the optical segment orientations (the ``segK_quat_*`` columns, computed by the optical system from the
markers), interpolated (slerp) to the estimate's times where both neighbouring optical frames exist. The truth of
a hinge is the twist of the relative orientation about its axis; of the spherical joint, the relative orientation.
Printed per joint, over the frames after ``--skip`` seconds: the RMS error (deg: the hinge angle, or the angle of
the spherical joint's rotation error), the RMS of error / reported std, the mean reported std (deg), and the
geodesic error of the relative orientation (deg, as the RING paper reports it; for a hinge it includes the part of
the optical relative orientation that is not about the hinge axis).

``key=value`` pairs are estimation options (e.g. ``jerk_std=300``), over the model's ``[estimation]`` table.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from kinefuse.api import estimate, load_options
from kinefuse.sensors import load_model

from common import option_value  # (bench/, the script's folder, is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "docs" / "models" / "ring_chain.toml"
DATA = ROOT.parent / "shared" / "data" / "ring_chain" / "trial1"
HINGES = {"seg3": 0, "seg4": 1, "seg5": 2}  # hinge segment -> axis index (x, y, z)
SENSORS = {"imu": ("acc", "gyr"), "imu-mag": ("acc", "gyr", "mag"), "imu-markers": ("acc", "gyr", "marker"),
           "markers": ("marker",), "all": ("acc", "gyr", "mag", "marker")}


def read_table(path: Path) -> tuple[list[str], np.ndarray]:
    """A ring_chain CSV: '#' lines, a header row, then numbers."""
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    return lines[0].split(","), np.genfromtxt(lines[1:], delimiter=",")


def optical_orientations(start: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Optical time (s, 30 Hz, shifted by -start) and the segment quaternions (T, 5, 4), w x y z, NaN where
    missing."""
    names, values = read_table(DATA / "omc.csv")
    q = np.stack([values[:, [names.index(f"seg{k}_quat_{c}") for c in "wxyz"]] for k in range(1, 6)], 1)
    return np.arange(len(values)) / 30.0 - start, q


def mapping_text(imu: str, kinds: tuple[str, ...], offset: float, start: float) -> str:
    """A mapping file for the chosen sensors (absolute paths)."""
    out = []
    imu_kinds = [k for k in kinds if k != "marker"]
    if imu_kinds:
        out.append(f'[[sources]]\nfile = "{DATA / f"imu_{imu}.csv"}"\nrate = 40.0\ncomment = "#"\n'
                   f"time_offset = {offset - start!r}\n")
        unit = {"acc": "m/s^2", "gyr": "rad/s", "mag": "au"}
        for k in range(1, 6):
            for kind in imu_kinds:
                cols = ", ".join(f'"seg{k}_{kind}_{c}"' for c in "xyz")
                out.append(f'[[sources.channels]]\nsensor = "imu{k}_{kind}"\ncolumns = [{cols}]\nunit = "{unit[kind]}"\n')
    if "marker" in kinds:
        out.append(f'[[sources]]\nfile = "{DATA / "omc.csv"}"\nrate = 30.0\ncomment = "#"\ntime_offset = {-start!r}\n')
        for k in range(1, 6):
            for i in range(1, 5):
                cols = ", ".join(f'"seg{k}_marker{i}_{c}"' for c in "xyz")
                out.append(f'[[sources.channels]]\nsensor = "seg{k}_marker{i}"\ncolumns = [{cols}]\nunit = "m"\n')
    return "\n".join(out)


def field_from_imus(imu: str) -> np.ndarray:
    """The magnetic field in the world, from the IMU readings alone: its norm and dip are the medians over the
    trial and the IMUs of |m| and of the angle between m and the accelerometer's (mostly gravity's) up; its
    heading is arbitrary (+y). Medians, not means: in the disturbed first and last seconds the angle reads up
    to 140 deg off. Over 5-58 s the IMUs' own medians are 155.3-163.9 deg from up; the median over everything is
    159.7 deg, within 4.6 deg of each, but the mean is 151.8 deg, 3.5-12.1 deg off, beyond the model's
    ``dip_tolerance`` (0.15 rad, 8.6 deg) for three of them."""
    names, v = read_table(DATA / f"imu_{imu}.csv")
    norms, cosines = [], []
    for k in range(1, 6):
        a = v[:, [names.index(f"seg{k}_acc_{c}") for c in "xyz"]]
        m = v[:, [names.index(f"seg{k}_mag_{c}") for c in "xyz"]]
        norms.append(np.linalg.norm(m, axis=1))
        cosines.append(np.sum(a * m, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(m, axis=1))
    norm, dip = float(np.median(np.concatenate(norms))), float(np.arcsin(-np.median(np.concatenate(cosines))))
    return norm * np.array([0.0, np.cos(dip), -np.sin(dip)])


def segment_slerp(t_opt: np.ndarray, q_opt: np.ndarray, k: int) -> Slerp:
    """Segment ``k``'s optical orientation as a function of time (slerp over its frames that exist)."""
    good = ~np.isnan(q_opt[:, k]).any(axis=1)
    return Slerp(t_opt[good], Rotation.from_quat(q_opt[good, k][:, [1, 2, 3, 0]]))


def model_spec(kinds: tuple[str, ...]) -> dict:
    """docs/models/ring_chain.toml as a dict, with only the sensors of ``kinds`` (acc, gyr, mag, marker), and
    without the marker cluster segments when there are no markers."""
    spec = tomllib.loads(MODEL.read_text())
    spec["sensors"] = [s for s in spec["sensors"]
                       if (s["type"] == "marker" and "marker" in kinds) or s["name"].rsplit("_", 1)[-1] in kinds]
    if "marker" not in kinds:
        spec["segments"] = [s for s in spec["segments"] if not s["name"].endswith("_cluster")]
    return spec


def truth_at(t: np.ndarray, t_opt: np.ndarray, q_opt: np.ndarray) -> tuple[np.ndarray, list[Rotation]]:
    """Where the truth exists at ``t`` (both neighbouring optical frames of all segments), and each segment's
    orientation there."""
    ok_opt = ~np.isnan(q_opt).any(axis=(1, 2))
    i = np.searchsorted(t_opt, t)
    inside = (i > 0) & (i < len(t_opt))
    ic = np.clip(i, 1, len(t_opt) - 1)
    valid = inside & ok_opt[ic] & ok_opt[ic - 1]
    rots = []
    for k in range(5):
        sl = segment_slerp(t_opt, q_opt, k)
        rots.append(sl(np.clip(t[valid], sl.times[0], sl.times[-1])))
    return valid, rots


def joint_errors(res, valid: np.ndarray, rots: list[Rotation], late: np.ndarray) -> list[tuple]:
    """(joint, RMS error deg, RMS error/std, mean std deg, RMS geodesic relative-orientation error deg) per joint."""
    rows = []
    rel_true = {f"seg{k + 1}": rots[k - 1].inv() * rots[k] for k in range(1, 5)}  # parent -> child
    for seg, rel in rel_true.items():
        if seg in HINGES:
            ax = HINGES[seg]
            qt = rel.as_quat()  # x y z w
            twist = 2 * np.arctan2(qt[:, ax], qt[:, 3])
            est = res.value(f"{seg}.angle")[valid]
            std = res.std(f"{seg}.angle")[valid]
            err = np.angle(np.exp(1j * (est - twist)))
            ratio = err / std
            axis = np.zeros(3)
            axis[ax] = 1.0
            rel_est = Rotation.from_rotvec(est[:, None] * axis)
            if f"{seg}_play.ry" in res.names:  # the play under the hinge (docs/models/ring_chain.toml)
                play = np.stack([0 * est] + [res.value(f"{seg}_play.{c}")[valid] for c in ("ry", "rz")], 1)
                rel_est = Rotation.from_rotvec(play) * rel_est
        else:
            rv = np.stack([res.value(f"{seg}.{c}")[valid] for c in ("rx", "ry", "rz")], 1)
            sd = np.stack([res.std(f"{seg}.{c}")[valid] for c in ("rx", "ry", "rz")], 1)
            rel_est = Rotation.from_rotvec(rv)
            d = (rel_est.inv() * rel).as_rotvec()  # the error in the joint's child frame
            err = np.linalg.norm(d, axis=1)
            # the rotation-vector difference over its std, per component, in the frames counted and away from the
            # rotation vector's singularity at pi
            dv = rel.as_rotvec() - rv
            ratio = (dv / sd)[late & (np.linalg.norm(rv, axis=1) < 2.5)]
            std = np.linalg.norm(sd, axis=1)
        geo = np.linalg.norm((rel_est.inv() * rel).as_rotvec(), axis=1)
        ratio = ratio if seg not in HINGES else ratio[late]
        rows.append((seg, np.degrees(np.sqrt(np.mean(err[late] ** 2))), float(np.sqrt(np.mean(ratio**2))),
                     np.degrees(np.mean(std[late])), np.degrees(np.sqrt(np.mean(geo[late] ** 2)))))
    return rows


def find_time_offset(imu: str) -> None:
    """Print the RMS gyroscope-minus-optical angular velocity for IMU clock shifts of 0-30 ms."""
    names, v = read_table(DATA / f"imu_{imu}.csv")
    t_opt, q = optical_orientations()
    ti = np.arange(len(v)) / 40.0
    sel = (ti > 1.0) & (ti < t_opt[-1] - 1.0)
    for lag in np.arange(0.0, 0.0301, 0.0025):
        total = 0.0
        for k in range(5):
            sl = segment_slerp(t_opt, q, k)
            h = 1 / 60
            w_opt = (sl(ti[sel] + lag - h).inv() * sl(ti[sel] + lag + h)).as_rotvec() / (2 * h)
            gyr = v[sel][:, [names.index(f"seg{k + 1}_gyr_{c}") for c in "xyz"]]
            total += np.mean((w_opt - gyr) ** 2)
        print(f"  IMU time + {1000 * lag:4.1f} ms: gyroscope - optical angular velocity RMS "
              f"{np.sqrt(total / 5):.4f} rad/s")


def run(imu: str, sensors: str, method: str, start: float, duration: float | None, skip: float,
        offset: float, overrides: dict) -> tuple[list[tuple], dict]:
    """Estimate one case; the per-joint rows and a few run facts."""
    kinds = SENSORS[sensors]
    spec = model_spec(kinds)
    if "mag" in kinds:
        spec["model"]["magnetic_field"] = field_from_imus(imu).tolist()
    model = load_model(spec)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ring_chain.map.toml"
        path.write_text(mapping_text(imu, kinds, offset, start))
        from kinefuse.io.mapping import read_mapping

        rec = read_mapping(path)
    if duration is not None:
        keep_t = (rec.time >= 0) & (rec.time <= duration)
    else:
        keep_t = rec.time >= 0
    rec = dataclasses.replace(rec, time=rec.time[keep_t], values=rec.values[keep_t])
    t0 = time.perf_counter()
    options = dataclasses.replace(load_options(model), **overrides)  # the model's [estimation], then these
    res = estimate(model, rec, method=method, options=options)
    wall = time.perf_counter() - t0
    t_opt, q = optical_orientations(start)
    valid, rots = truth_at(res.time, t_opt, q)
    late = res.time[valid] >= skip
    rel = rots[0].inv() * rots[1]  # the spherical joint, optical
    est = Rotation.from_rotvec(np.stack([res.value(f"seg2.{c}")[valid] for c in ("rx", "ry", "rz")], 1))
    world_error = rots[0].apply((rel * est.inv()).as_rotvec())  # its error resolved in the world frame (z up)
    facts = {"frames": len(res.time), "wall": wall, "warnings": res.summary.get("warnings", []),
             "events": res.summary.get("events", []), "time": res.time[valid], "ball_world_error": world_error}
    return joint_errors(res, valid, rots, late), facts


def print_by_time(t: np.ndarray, error: np.ndarray, width: float = 3.0) -> None:
    """The spherical joint's error per ``width`` seconds: RMS about the world's x, y and z (vertical) axes."""
    print(f"  spherical joint error by time (deg RMS about world x, y, z; z vertical), {width:g} s bins:")
    for b in np.arange(0.0, t[-1], width):
        s = (t >= b) & (t < b + width)
        if s.any():
            x, y, z = np.degrees(np.sqrt(np.mean(error[s] ** 2, axis=0)))
            print(f"    {b:5.1f}-{b + width:5.1f} s  {x:6.2f} {y:6.2f} {z:6.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--imu", default="rigid", choices=("rigid", "nonrigid"))
    ap.add_argument("--sensors", default="imu", choices=tuple(SENSORS))
    ap.add_argument("--method", default="filter", choices=("filter", "smoother"))
    ap.add_argument("--start", type=float, default=0.0, help="first second of the trial used")
    ap.add_argument("--duration", type=float, default=None, help="seconds used (default: to the end)")
    ap.add_argument("--skip", type=float, default=5.0, help="seconds left out of the statistics (calibration)")
    ap.add_argument("--time-offset", type=float, default=0.015, help="s added to the IMU times")
    ap.add_argument("--find-time-offset", action="store_true")
    ap.add_argument("--by-time", action="store_true", help="also print the spherical joint's error per 3 s")
    ap.add_argument("overrides", nargs="*", help="estimation options, key=value")
    a = ap.parse_args()
    if not DATA.exists():
        raise SystemExit(f"shared data not found: {DATA}")
    if a.find_time_offset:
        find_time_offset(a.imu)
        return
    overrides = {k: option_value(v) for k, v in (o.split("=", 1) for o in a.overrides)}
    rows, facts = run(a.imu, a.sensors, a.method, a.start, a.duration, a.skip, a.time_offset, overrides)
    print(f"ring_chain imu_{a.imu}, {a.sensors}, {a.method}: {facts['frames']} frames in {facts['wall']:.1f} s; "
          f"statistics after {a.skip} s")
    print(f"  {'joint':6s} {'RMSE deg':>9s} {'err/std':>8s} {'std deg':>8s} {'geodesic deg':>13s}")
    for seg, rmse, ratio, std, geo in rows:
        print(f"  {seg:6s} {rmse:9.2f} {ratio:8.2f} {std:8.2f} {geo:13.2f}")
    for w in facts["warnings"]:
        print("  warning:", w)
    if a.by_time:
        print_by_time(facts["time"], facts["ball_world_error"])


if __name__ == "__main__":
    main()
