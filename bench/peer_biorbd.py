"""biorbd as a peer on the shared gait2354 walking trial (issue 5: benchmarks against peers).

Runs biorbd's extended Kalman filter (``KalmanReconsMarkers``) and its least-squares inverse kinematics
(``biorbd.InverseKinematics``) on ``subject01_walk1.trc`` with the scaled gait2354 model converted to bioMod,
so a benchmark runner can time them beside kinefuse and OpenSim.  ``python bench/peer_biorbd.py`` prints
speed, marker residuals and the difference from OpenSim 4.6's IK.

The bioMod is in metres in the same Y-up lab frame as OpenSim and the TRC; its generalized coordinates are
OpenSim's (same values, radians / metres), see :data:`OSIM_COORDS`.  One modelling difference: the knee
translations, splines of knee angle in OpenSim, are a fixed offset in the bioMod, so shank and foot markers
of OpenSim's own solution sit a few mm further off on the bioMod.
"""

from __future__ import annotations

import contextlib
import io
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np

DATA = Path(os.environ.get("KINEFUSE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
TRIAL = DATA / "gait2354_walk"
BIOMOD = TRIAL / "biorbd" / "subject01_simbody.bioMod"
TRC = TRIAL / "subject01_walk1.trc"
REFERENCE = TRIAL / "subject01_walk1_ik_osim46.mot"
ERRORS = TRIAL / "subject01_walk1_ik_marker_errors.sto"

# bioMod joint segment -> OpenSim coordinates, in the segment's X, Y, Z DoF order.  biobuddy orients each
# joint frame so that its X, Y, Z axes are the OpenSim CustomJoint's rotation1..3 (or translation1..3) axes.
_JOINTS = {
    "pelvis_translation": ("pelvis_tx", "pelvis_ty", "pelvis_tz"),
    "pelvis_rotation_transform": ("pelvis_tilt", "pelvis_list", "pelvis_rotation"),
    "torso_rotation_transform": ("lumbar_extension", "lumbar_bending", "lumbar_rotation"),
}
for _s in "rl":
    _JOINTS.update({
        f"femur_{_s}_rotation_transform": (f"hip_flexion_{_s}", f"hip_adduction_{_s}", f"hip_rotation_{_s}"),
        f"tibia_{_s}_rotation_transform": (f"knee_angle_{_s}",),
        f"tibia_{_s}_offset_ankle_angle_{_s}": (f"ankle_angle_{_s}",),
        f"talus_{_s}_offset_subtalar_angle_{_s}": (f"subtalar_angle_{_s}",),
        f"toes_{_s}_rotation_transform": (f"mtp_angle_{_s}",),
    })

TORSO_MARKERS = ("Sternum", "R.Acromium", "L.Acromium", "Top.Head")
COMPARED = ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l")


def available() -> bool:
    """True when biorbd imports and the bioMod file is present."""
    try:
        import biorbd  # noqa: F401
    except ImportError:
        return False
    return BIOMOD.is_file()


def load(path: str | Path = BIOMOD):
    """The ``biorbd.Model`` read from a bioMod file."""
    import biorbd

    return biorbd.Model(str(path))


def coordinate_names(model) -> list[str]:
    """The model's DoF names in q order (e.g. ``femur_r_rotation_transform_RotX``)."""
    return [n.to_string() for n in model.nameDof()]


def osim_name(dof: str) -> str:
    """The OpenSim coordinate a bioMod DoF name stands for (``femur_r_rotation_transform_RotX`` -> ``hip_flexion_r``)."""
    segment, axis = dof.rsplit("_", 1)
    return _JOINTS[segment]["XYZ".index(axis[-1])]


#: bioMod DoF name -> OpenSim coordinate name, all 23 DoFs (``pelvis_translation_TransX`` -> ``pelvis_tx``, ...).
OSIM_COORDS = {
    f"{seg}_{'Trans' if seg.endswith('translation') else 'Rot'}{'XYZ'[i]}": c
    for seg, coords in _JOINTS.items()
    for i, c in enumerate(coords)
}


def is_rotation(dof: str) -> bool:
    """True for a rotational DoF (radians), False for a translation (metres)."""
    return "_Rot" in dof


def marker_array(model, rec) -> np.ndarray:
    """Measured markers as ``(3, n_markers, T)`` metres in the bioMod's marker order, NaN where not in ``rec``.

    ``rec`` is a kinefuse TRC recording (labels with '.' written as '_').
    """
    names = [n.to_string() for n in model.markerNames()]
    have = set(rec.sensor_names())
    out = np.full((3, len(names), rec.nframes), np.nan)
    for j, name in enumerate(names):
        label = name.replace(".", "_")
        if label in have:
            out[:, j, :] = rec.select(label, ("x", "y", "z")).T
    return out


def run_kalman(model, markers: np.ndarray, rate: float, q_init: np.ndarray | None = None):
    """biorbd's marker extended Kalman filter over all frames: ``(q (T, nq), seconds)``.

    Default ``KalmanParam`` noise (1e-10) and error (1e-5) factors, frequency = trial rate.  Initialisation
    is biorbd's own: the state starts at ``q_init`` (zeros unless given, with zero velocity) and the first
    ``reconstructFrame`` iterates 2 x 50 times on frame 0 (root markers, then all), resetting the covariance
    and velocities each time.  That warm-up is inside the timed loop.  Missing markers (NaN) count as
    occluded.  Only the estimator loop is timed.
    """
    import biorbd

    n = markers.shape[2]
    frames = [np.ascontiguousarray(markers[:, :, i].T).reshape(-1) for i in range(n)]
    kalman = biorbd.KalmanReconsMarkers(model, biorbd.KalmanParam(frequency=float(rate)))
    if q_init is not None:
        kalman.setInitState(biorbd.GeneralizedCoordinates(np.asarray(q_init, float)), None, None)
    q = biorbd.GeneralizedCoordinates(model)
    qdot = biorbd.GeneralizedVelocity(model)
    qddot = biorbd.GeneralizedAcceleration(model)
    out = np.empty((n, model.nbQ()))
    t0 = time.perf_counter()
    for i, frame in enumerate(frames):
        kalman.reconstructFrame(model, frame, q, qdot, qddot)
        out[i] = q.to_array()
    return out, time.perf_counter() - t0


def run_ik(model, markers: np.ndarray, method: str = "lm"):
    """biorbd's frame-by-frame least-squares IK (scipy ``least_squares``, marker Jacobians from biorbd).

    ``method="lm"`` (biorbd's default): bounded 'trf' from mid-range on frame 0, then unbounded
    Levenberg-Marquardt warm-started from the previous frame.  Unweighted, NaN markers dropped.
    Returns ``(q (T, nq), seconds)``.
    """
    import biorbd

    ik = biorbd.InverseKinematics(model, markers)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # solve() prints a progress line every 100 frames
        q = ik.solve(method)
    return np.array(q).T, time.perf_counter() - t0


def model_markers(model, q: np.ndarray) -> np.ndarray:
    """Model marker positions ``(3, n_markers, T)`` for ``q`` of shape ``(T, nq)``."""
    return np.stack([np.array([m.to_array() for m in model.markers(qi)]).T for qi in q], axis=2)


def marker_rms(model, q: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """Per-frame RMS (m) over present markers of the 3-D distance between model and measured markers."""
    d = np.linalg.norm(model_markers(model, q) - markers, axis=0)
    return np.sqrt(np.nanmean(d**2, axis=0))


def reference_q(model, ref) -> np.ndarray:
    """OpenSim's IK (kinefuse ``read_sto`` table, degrees) as bioMod q ``(T_ref, nq)`` in radians / metres."""
    cols = []
    for dof in coordinate_names(model):
        v = np.asarray(ref.column(osim_name(dof)), float)
        cols.append(np.deg2rad(v) if is_rotation(dof) else v)
    return np.stack(cols, axis=1)


def degrees_vs_reference(model, q: np.ndarray, ref, rate: float, coords=COMPARED) -> dict[str, float]:
    """RMS difference (deg) between ``q`` (all trial frames) and OpenSim's IK, on the reference's frames."""
    frames = np.rint(np.asarray(ref.time) * rate).astype(int)
    names = coordinate_names(model)
    qref = reference_q(model, ref)
    out = {}
    for c in coords:
        j = next(k for k, d in enumerate(names) if osim_name(d) == c)
        out[c] = float(np.degrees(np.sqrt(np.mean((q[frames, j] - qref[:, j]) ** 2))))
    return out


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def main(repeats: int = 5) -> None:
    """Time both biorbd methods on the walking trial and compare them with OpenSim's IK."""
    import biorbd

    from kinefuse.io.sto import read_sto
    from kinefuse.io.trc import read_trc

    if not available():
        raise SystemExit(f"biorbd or {BIOMOD} not available")
    model = load()
    rec, meta = read_trc(TRC)
    markers = marker_array(model, rec)
    ref = read_sto(REFERENCE)
    present = int(np.isfinite(markers[0]).all(axis=1).sum())
    frames = np.rint(np.asarray(ref.time) * meta.rate).astype(int)
    print(f"biorbd {biorbd.__version__}; {BIOMOD.name}: {model.nbQ()} DoF, {model.nbMarkers()} markers "
          f"({present} in the TRC); {rec.nframes} frames at {meta.rate:g} Hz; RSS {_peak_rss_mib():.0f} MiB")
    floor = marker_rms(model, reference_q(model, ref), markers[:, :, frames])
    own = 1000 * np.mean(read_sto(ERRORS).column("marker_error_RMS")) if ERRORS.is_file() else float("nan")
    print(f"OpenSim IK (frames {frames[0]}-{frames[-1]}): marker RMS {own:.1f} mm on its model, "
          f"{1000 * floor.mean():.1f} mm replayed on the bioMod")

    methods = {"kalman": lambda: run_kalman(model, markers, meta.rate), "ik_lm": lambda: run_ik(model, markers)}
    for name, fn in methods.items():
        runs = [fn() for _ in range(repeats)]
        fps = [rec.nframes / s for _, s in runs]
        q = runs[-1][0]
        rms = marker_rms(model, q, markers)
        deg = degrees_vs_reference(model, q, ref, meta.rate)
        print(f"\n[{name}] frames {rec.nframes}; frames/s median {statistics.median(fps):.1f} "
              f"(min {min(fps):.1f}, max {max(fps):.1f}, {repeats} runs); peak RSS {_peak_rss_mib():.0f} MiB")
        print(f"  marker RMS mean {1000 * rms.mean():.1f} mm (all frames), {1000 * rms[frames].mean():.1f} mm "
              f"(OpenSim window); max {1000 * rms.max():.1f} mm")
        print("  RMS diff vs OpenSim (deg): " + ", ".join(f"{c} {v:.2f}" for c, v in deg.items()))
        if name == "kalman":  # frame 0 carries biorbd's 2 x 50-iteration initialisation
            first = statistics.median(run_kalman(model, markers[:, :, :1], meta.rate)[1] for _ in range(repeats))
            rest = (statistics.median(s for _, s in runs) - first) / (rec.nframes - 1)
            print(f"  frame 0 (initialisation) {1000 * first:.0f} ms; later frames {1 / rest:.1f} frames/s")

    # OpenSim weights the pelvis markers 10x and the (badly placed) torso markers 0.1-1x; biorbd has no
    # marker weights, so show the unweighted fit without the 4 torso markers as well.
    torso = [j for j, n in enumerate(model.markerNames()) if n.to_string() in TORSO_MARKERS]
    masked = markers.copy()
    masked[:, torso, :] = np.nan
    deg = degrees_vs_reference(model, run_ik(model, masked)[0], ref, meta.rate)
    print("\n[ik_lm, torso markers dropped] RMS diff vs OpenSim (deg): "
          + ", ".join(f"{c} {v:.2f}" for c, v in deg.items()))


if __name__ == "__main__":
    main()
