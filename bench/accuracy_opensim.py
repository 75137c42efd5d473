"""kinefuse against OpenSim 4.6's inverse kinematics on the shared walking trials (issue 4, item 5).

    python bench/accuracy_opensim.py CASE [--method filter|smoother] [--calibration all|sensors|off]
                                          [--no-ik-setup | --ik-setup FILE] [--no-static] [--out DIR]
                                          [--scale-setup [--whole-static]] [option=value ...]

CASE is one of:

* ``gait2354-scaled``: ``gait2354_walk/subject01_simbody.osim`` (scaled by OpenSim) on ``subject01_walk1.trc``;
* ``gait2354-generic``: the unscaled ``gait2354_simbody.osim`` with the markers of
  ``gait2354_Scale_MarkerSet.xml`` (``--marker-set``), calibrated from ``subject01_static.trc`` (``--static``)
  and the walk itself: no separate scaling step;
* ``rajagopal``: ``rajagopal_walk/subject_walk_scaled.osim`` on ``markers_walk.trc`` (static ``static_walk_1.trc``).

The IK setup of the trial is passed (``--ik-setup``) unless ``--no-ik-setup``; ``--ik-setup FILE`` passes another
(e.g. a copy with some tasks off; the marker RMS is still over the markers of the case's own setup, those
OpenSim's reference run used). The static trial is passed for the generic model unless ``--no-static``. ``--scale-setup`` passes
``subject01_Setup_Scale.xml`` (``--scale-setup``) instead, whose static trial is the marker placer's frames
(``--whole-static``: the whole static file as well).
``option=value`` pairs set ``[estimation]`` options (numbers or strings).

Prints, per OpenSim coordinate, the RMS difference from OpenSim's IK over the frames OpenSim solved (deg, or
mm for translations) and kinefuse's mean std there; the per-frame 3D marker RMS as OpenSim computes it
(``marker_error_RMS``: over the markers the IK setup uses, with kinefuse's estimated placements and segment
offsets), averaged over frames, beside OpenSim's; and for a calibrated run the estimated segment lengths beside
the model's and OpenSim's scaled model's; for ``rajagopal``, also both OpenSim 4.6's IK and kinefuse against a
second reference, the original study's kinematics (``coordinates.sto``: IK with the authors' own scaled model and
setup, then RRA). The numbers in the issue notes and ``docs/real_data.md`` come from
this script (not a speed benchmark).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import tomli_w

from kinefuse.analysis.markers import marker_error_rms
from kinefuse.api import estimate, load_model, load_options
from kinefuse.io.ik_setup import read_ik_setup
from kinefuse.io.osim import read_marker_set, read_osim
from kinefuse.io.osim_model import model_from_osim
from kinefuse.io.markers import label_to_name
from kinefuse.io.sto import read_sto
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import read_toml

from common import option_value  # (bench/, the script's folder, is on sys.path)

DATA = Path(os.environ.get("KINEFUSE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
CASES = {
    "gait2354-scaled": dict(model="gait2354_walk/subject01_simbody.osim", trial="gait2354_walk/subject01_walk1.trc",
                            setup="gait2354_walk/subject01_Setup_IK.xml", static=None, marker_set=None,
                            ref="gait2354_walk/subject01_walk1_ik_osim46.mot", scaled=None,
                            errors="gait2354_walk/subject01_walk1_ik_marker_errors.sto"),
    "gait2354-generic": dict(model="gait2354_walk/gait2354_simbody.osim", trial="gait2354_walk/subject01_walk1.trc",
                             setup="gait2354_walk/subject01_Setup_IK.xml", static="gait2354_walk/subject01_static.trc",
                             marker_set="gait2354_walk/gait2354_Scale_MarkerSet.xml",
                             ref="gait2354_walk/subject01_walk1_ik_osim46.mot",
                             scaled="gait2354_walk/subject01_simbody.osim",
                             scale_setup="gait2354_walk/subject01_Setup_Scale.xml",
                             errors="gait2354_walk/subject01_walk1_ik_marker_errors.sto"),
    "rajagopal": dict(model="rajagopal_walk/subject_walk_scaled.osim", trial="rajagopal_walk/markers_walk.trc",
                      setup="rajagopal_walk/ik_tasks_walk.xml", static="rajagopal_walk/static_walk_1.trc",
                      marker_set=None, ref="rajagopal_walk/markers_walk_ik_osim46.mot", scaled=None,
                      errors="rajagopal_walk/markers_walk_ik_marker_errors.sto",
                      rra="rajagopal_walk/coordinates.sto"),
}
FLEXION = ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", choices=sorted(CASES))
    ap.add_argument("--method", default="filter", choices=("filter", "smoother"))
    ap.add_argument("--calibration", default=None, choices=("all", "sensors", "off"))
    ap.add_argument("--no-ik-setup", action="store_true")
    ap.add_argument("--ik-setup", default=None, help="an IK setup or task file instead of the case's own")
    ap.add_argument("--no-static", action="store_true")
    ap.add_argument("--scale-setup", action="store_true",
                    help="pass the case's OpenSim scale setup: its static trial (the placer's time range) instead of "
                         "the whole static file, its marker placer's tasks")
    ap.add_argument("--whole-static", action="store_true", help="with --scale-setup: pass the whole static file too")
    ap.add_argument("--out", default=None, help="also write the result files here")
    ap.add_argument("--config", default=None, help="a kinefuse --config file (option=value pairs are added to it)")
    ap.add_argument("--offset-std", type=float, default=0.02, help="prior std of the segment offsets (m)")
    ap.add_argument("--marker-std", type=float, default=0.02, help="prior std of the marker placements (m)")
    ap.add_argument("options", nargs="*", help="[estimation] option=value pairs")
    a = ap.parse_intermixed_args(argv)
    c = CASES[a.case]
    if not DATA.is_dir():
        sys.exit(f"no shared data at {DATA} (set KINEFUSE_DATA)")
    path = lambda key: None if c[key] is None else DATA / c[key]  # noqa: E731
    osim = read_osim(path("model"))
    if c["marker_set"]:
        osim = read_marker_set(path("marker_set"), osim)
    model = model_from_osim(osim, offset_std=a.offset_std, marker_std=a.marker_std)
    model = replace(model, marker_set=None if c["marker_set"] is None else str(path("marker_set")))
    overrides = {}
    for kv in a.options:
        key, _, val = kv.partition("=")
        overrides[key] = option_value(val)
    setup = None if a.no_ik_setup else Path(a.ik_setup) if a.ik_setup else path("setup")
    static = None if a.no_static or (a.scale_setup and not a.whole_static) else path("static")
    if a.scale_setup and not c.get("scale_setup"):
        sys.exit(f"{a.case} has no scale setup")
    scale_setup = DATA / c["scale_setup"] if a.scale_setup else None
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "config.toml"  # the overrides as a user's --config file would give them
        table = read_toml(a.config, "config file") if a.config else {}
        table.setdefault("estimation", {}).update(overrides)
        config.write_text(tomli_w.dumps(table))
        options = load_options(model, config, a.calibration)
        res = estimate(model, path("trial"), method=a.method, config=config, calibration=a.calibration,
                       ik_setup=setup, static=static, scale_setup=scale_setup)
    if a.out:
        res.write(a.out)
    s = res.summary
    print(f"{a.case}: {len(res.time)} frames, {s['frames_per_second']:.1f} frames/s, method {a.method}, "
          f"prior stds: offsets {a.offset_std} m, markers {a.marker_std} m, "
          f"calibration {options.calibration}, ik setup {'no' if setup is None else 'yes'}, "
          f"static {'no' if static is None and scale_setup is None else 'yes'}"
          f"{', scale setup' if scale_setup is not None else ''}")
    for n in res.notes:
        print(f"  note: {n[:150]}")
    ref = read_sto(path("ref"))
    win = np.flatnonzero((res.time >= ref.time[0] - 1e-9) & (res.time <= ref.time[-1] + 1e-9))
    print("coordinate: RMS difference from OpenSim IK (deg or mm) / kinefuse's mean std there")
    flex = []
    for col in ref.columns:
        names = [n for n in res.names if n.endswith("." + col) and n.count(".") == 1]
        if not names:
            continue
        trans = col.endswith(("_tx", "_ty", "_tz"))
        scale = 1000.0 if trans else 180.0 / np.pi
        want = ref.column(col) * scale if trans else np.radians(ref.column(col)) * scale
        if len(ref.time) != len(win):
            want = np.interp(res.time[win], ref.time, want)
        d = np.sqrt(np.mean((res.value(names[0])[win] * scale - want) ** 2))
        if col in FLEXION:
            flex.append(d)
        print(f"  {col:24s} {d:7.2f} / {np.mean(res.std(names[0])[win]) * scale:6.2f}")
    if flex:
        print(f"hip/knee/ankle flexion: max RMS difference {max(flex):.2f} deg")
    if c.get("rra"):  # a second reference: the original authors' kinematics (their model and setup, IK then RRA)
        with warnings.catch_warnings():  # (its header says 40 columns for its 32: known, and harmless here)
            warnings.simplefilter("ignore")
            rra = read_sto(DATA / c["rra"])
        print(f"coordinate: RMS difference from {c['rra']} (the original study's IK, then RRA; "
              f"{rra.time[0]:g}-{rra.time[-1]:g} s), deg: OpenSim 4.6's IK above / kinefuse")
        for col in FLEXION + ("pelvis_tilt", "hip_rotation_r", "hip_rotation_l"):
            want = np.degrees(rra.column(next(x for x in rra.columns if col in x.split("/"))))
            names = [n for n in res.names if n.endswith("." + col) and n.count(".") == 1]
            t_ik = (ref.time >= rra.time[0]) & (ref.time <= rra.time[-1])
            t_kf = (res.time >= rra.time[0]) & (res.time <= rra.time[-1])
            d_ik = ref.column(col)[t_ik] - np.interp(ref.time[t_ik], rra.time, want)
            d_kf = np.degrees(res.value(names[0])[t_kf]) - np.interp(res.time[t_kf], rra.time, want)
            print(f"  {col:24s} {np.sqrt(np.mean(d_ik ** 2)):7.2f} / {np.sqrt(np.mean(d_kf ** 2)):6.2f}")
    # the markers OpenSim's reference run used: its own setup's, whatever kinefuse was given
    used = [label_to_name(m) for m, w in read_ik_setup(path("setup")).marker_weights.items() if w > 0]
    names, errors = res.marker_errors(path("trial"), used)  # the markers OpenSim's IK used: a task, and in the file
    ours = marker_error_rms(errors[win])
    theirs = read_sto(path("errors")).column("marker_error_RMS")
    print(f"marker RMS (per frame, 3D, mean over frames, {len(names)} markers): kinefuse {1000 * np.mean(ours):.2f} mm, "
          f"OpenSim {1000 * np.mean(theirs):.2f} mm")
    if options.calibration != "off":
        frames, tau = residual_correlation_time(res, path("trial"), used)
        print(f"marker residuals with the final calibration: integrated correlation time {tau:.1f} frames, so the "
              f"{frames} frames count as about {frames / tau:.1f} independent ones (static_weight)")
    if options.calibration != "off" and c["scaled"]:
        scaled = load_model(DATA / c["scaled"])
        body, sb = model.body, scaled.body
        zero = np.zeros(body.ncoords)
        ours = forward(body, zero, offsets=res.offsets()[-1]).p  # segment origins at the zero pose
        prior = forward(body, zero).p
        theirs = forward(sb, np.zeros(sb.ncoords)).p
        print("segment: distance from its parent's joint centre at the zero pose (mm): generic prior / kinefuse / "
              "OpenSim's scaled model")
        for i, seg in enumerate(body.segments):
            if seg.parent < 0 or seg.name not in sb.segment_names:
                continue
            k, pk = sb.segment_index(seg.name), sb.segment_index(body.segments[seg.parent].name)
            length = lambda p, a, b: 1000 * np.linalg.norm(p[a] - p[b])  # noqa: E731
            print(f"  {body.segments[seg.parent].name:>10s} -> {seg.name:10s} {length(prior, i, seg.parent):7.1f} / "
                  f"{length(ours, i, seg.parent):7.1f} / {length(theirs, k, pk):7.1f}")

def residual_correlation_time(res, trial: Path, markers: list[str], lags: int = 60) -> tuple[int, float]:
    """``(T, τ)``: the trial's frames and the integrated autocorrelation time (frames) of its marker residuals with
    the final calibration held (every frame's coordinates, the last frame's offsets and placements): their
    autocorrelation, each component's mean removed and averaged over the components, summed until it first turns
    negative, ``τ = 1 + 2 Σ ρ_k``. With errors that stay correlated over ``τ`` frames the trial's information about
    the calibration is that of about ``T / τ`` independent frames, where the filter counts ``T``: the overcount
    that ``static_weight`` evens, in the weight's units (a static trial of one pose being one frame)."""
    from kinefuse.analysis.markers import model_marker_positions

    rec = res._on_my_times(trial, None)
    sensors = [s for s in res.model.sensors if s.kind == "marker" and f"{s.name}.x" in rec.columns
               and s.name in markers]
    T = len(res.time)
    held = {s.name: np.broadcast_to(res.sensor_params(s)[-1, :3], (T, 3)) for s in sensors}
    q = np.stack([res.value(c) for c in res.model.body.coord_names], 1)
    offsets = np.broadcast_to(res.offsets()[-1], res.offsets().shape)
    pred = model_marker_positions(res.model, q, offsets, held)
    r = np.concatenate([pred[n] - rec.select(n, ("x", "y", "z")) for n in held], 1)
    r = r[:, np.all(np.isfinite(r), 0)]
    r = r - r.mean(0)
    rho = [1.0] + [float(np.mean(np.sum(r[:-k] * r[k:], 0) / np.sum(r * r, 0))) for k in range(1, min(lags, T - 1))]
    rho = np.array(rho)
    cut = int(np.argmax(rho < 0)) if np.any(rho < 0) else len(rho)
    return T, float(1 + 2 * rho[1:cut].sum())


if __name__ == "__main__":
    main()
