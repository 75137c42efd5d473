"""OpenSim as a peer on the shared walking trials (issue 5: benchmarks against peers).

Times OpenSim's inverse kinematics two ways, so a benchmark runner can put it beside kinefuse and biorbd:
the whole ``InverseKinematicsTool`` as a user runs it (:func:`run_tool`, model loading and file output
included) and only its per-frame ``InverseKinematicsSolver`` loop (:func:`run_solver`, set-up excluded).
``python bench/peer_opensim.py`` prints speed and the difference from the stored OpenSim 4.6 IK.

:func:`run_solver` rebuilds what the tool does internally (same marker weights, coordinate references,
accuracy and constraint weight; ``assemble`` at the first frame, ``track`` at every frame), so its result is
the tool's to the .mot's 8 printed decimals.  A setup is either an ``InverseKinematicsTool`` file or a bare
``IKTaskSet`` file (rajagopal's ``ik_tasks_walk.xml``: tool defaults, accuracy 1e-5, constraints exact).

The stored .mot files were made elsewhere: rerun here with the same settings, gait2354 differs by up to
0.08 deg and rajagopal by up to 5 deg (mtp angles; arms 1-2 deg) at the same marker RMS, coordinates that
the markers barely determine at accuracy 1e-5.  Against the tool's own .mot on this machine it is exact.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

DATA = Path(os.environ.get("KINEFUSE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
TRIALS = {  # name -> model, TRC, IK setup (tool or task set), stored OpenSim 4.6 IK
    "gait2354": tuple(DATA / "gait2354_walk" / f for f in (
        "subject01_simbody.osim", "subject01_walk1.trc", "subject01_Setup_IK.xml", "subject01_walk1_ik_osim46.mot")),
    "rajagopal": tuple(DATA / "rajagopal_walk" / f for f in (
        "subject_walk_scaled.osim", "markers_walk.trc", "ik_tasks_walk.xml", "markers_walk_ik_osim46.mot")),
}


def available() -> bool:
    """True when ``opensim`` imports and the gait2354 trial files are present."""
    try:
        import opensim  # noqa: F401
    except ImportError:
        return False
    return all(p.is_file() for p in TRIALS["gait2354"])


def _opensim():
    """``opensim``, with its log to the console only (no ``opensim.log`` in the working directory) and at
    error level (model info, missing-geometry warnings, per-frame errors)."""
    import opensim

    opensim.Logger.removeFileSink()
    opensim.Logger.setLevelString("Error")
    return opensim


def load_tool(setup_path):
    """An ``InverseKinematicsTool`` from a tool setup file, or a default tool with a bare ``IKTaskSet`` file."""
    opensim = _opensim()

    if ET.parse(setup_path).getroot().find("InverseKinematicsTool") is not None:
        return opensim.InverseKinematicsTool(str(setup_path))
    tool = opensim.InverseKinematicsTool()
    tool.set_IKTaskSet(opensim.IKTaskSet(str(setup_path)))
    return tool


def run_tool(model_path, trc_path, setup_path, out_dir) -> tuple[float, Path]:
    """Run the whole ``InverseKinematicsTool`` over the whole trial: ``(seconds, mot_path)``.

    Wall clock from loading the setup and the model to the written .mot.  The setup's model_file,
    marker_file, time_range and output paths are overridden (all absolute: ``run()`` changes directory to
    the setup file's); report_errors is off.
    """
    opensim = _opensim()

    times = opensim.TimeSeriesTableVec3(str(trc_path)).getIndependentColumn()  # untimed: the user knows them
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    mot = out_dir / (Path(trc_path).stem + "_ik.mot")
    t0 = time.perf_counter()
    tool = load_tool(setup_path)
    model = opensim.Model(str(model_path))  # keep a reference: setModel does not take ownership
    tool.setModel(model)
    tool.set_model_file(str(Path(model_path).resolve()))
    tool.setMarkerDataFileName(str(Path(trc_path).resolve()))
    tool.setStartTime(float(times[0]))
    tool.setEndTime(float(times[-1]))
    tool.set_results_directory(str(out_dir))
    tool.setOutputMotionFileName(str(mot))
    tool.set_report_errors(False)
    tool.set_report_marker_locations(False)
    if not tool.run():
        raise RuntimeError("InverseKinematicsTool.run() failed")
    return time.perf_counter() - t0, mot


def references(model, tool, trc_path):
    """The tool's references from its IKTaskSet: ``(MarkersReference, SimTKArrayCoordinateReference)``.

    As ``InverseKinematicsTool``: applied marker tasks give the marker weights (markers without a task are
    not tracked); applied coordinate tasks give constant references at the coordinate's default value
    (default_value) or the task's value (manual_value), weighted by the task weight.
    """
    opensim = _opensim()

    weights = opensim.SetMarkerWeights()
    coord_refs = opensim.SimTKArrayCoordinateReference()
    tasks = tool.get_IKTaskSet()
    for i in range(tasks.getSize()):
        task = tasks.get(i)
        if not task.getApply():
            continue
        if opensim.IKMarkerTask.safeDownCast(task) is not None:
            weights.cloneAndAppend(opensim.MarkerWeight(task.getName(), task.getWeight()))
            continue
        ct = opensim.IKCoordinateTask.safeDownCast(task)
        if ct.getValueType() == opensim.IKCoordinateTask.ManualValue:
            value = ct.getValue()
        elif ct.getValueType() == opensim.IKCoordinateTask.DefaultValue:
            value = model.getCoordinateSet().get(ct.getName()).getDefaultValue()
        else:
            raise NotImplementedError(f"coordinate task {ct.getName()}: from_file values")
        ref = opensim.CoordinateReference(ct.getName(), opensim.Constant(value))
        ref.setWeight(ct.getWeight())
        coord_refs.push_back(ref)
    # From a file path MarkersReference converts the TRC's units (mm here) to the model's metres.
    return opensim.MarkersReference(str(trc_path), weights), coord_refs


def run_solver(model_path, trc_path, setup_path):
    """Only OpenSim's per-frame IK loop over the whole trial: ``(q (T, ncoords), names, times, seconds)``.

    Model, state, references and ``InverseKinematicsSolver`` (the setup's accuracy and constraint weight) are
    built first, untimed; then ``assemble`` at the first frame and ``track`` at every frame are timed,
    reading the coordinates each frame.  ``q`` is in the model's coordinate-set order, radians / metres.
    """
    opensim = _opensim()

    tool = load_tool(setup_path)
    model = opensim.Model(str(model_path))
    state = model.initSystem()
    markers, coord_refs = references(model, tool, trc_path)
    solver = opensim.InverseKinematicsSolver(model, markers, coord_refs, tool.get_constraint_weight())
    solver.setAccuracy(tool.get_accuracy())
    coords = [model.getCoordinateSet().get(i) for i in range(model.getCoordinateSet().getSize())]
    times = np.asarray(markers.getMarkerTable().getIndependentColumn())
    q = np.empty((len(times), len(coords)))
    t0 = time.perf_counter()
    state.setTime(times[0])
    solver.assemble(state)
    for i, t in enumerate(times):
        state.setTime(t)
        solver.track(state)
        q[i] = [c.getValue(state) for c in coords]
    seconds = time.perf_counter() - t0
    return q, [c.getName() for c in coords], times, seconds


def frames_per_second(fn, nframes: int, repeats: int = 5) -> tuple[float, float, float]:
    """``(median, min, max)`` frames/s over ``repeats`` calls of ``fn() -> seconds``."""
    fps = [nframes / fn() for _ in range(repeats)]
    return statistics.median(fps), min(fps), max(fps)


def to_mot_units(q: np.ndarray, names, model_path) -> tuple[np.ndarray, list[str]]:
    """``q`` (rad / m) as a .mot writes it, and each column's unit: rotational coordinates in "deg",
    translational in "m", coupled ones (rajagopal's knee_angle_*_beta) as they are, "rad"."""
    opensim = _opensim()

    model = opensim.Model(str(model_path))  # a temporary Model would die under its CoordinateSet: segfault
    kinds = {opensim.Coordinate.Rotational: "deg", opensim.Coordinate.Translational: "m"}
    units = [kinds.get(model.getCoordinateSet().get(n).getMotionType(), "rad") for n in names]
    return np.where(np.array(units) == "deg", np.degrees(q), q), units


def abs_diff(q_mot: np.ndarray, names, times, mot_path) -> dict[str, float]:
    """Per coordinate, max |q - mot| (deg, or m for translations) over the .mot's frames (on the trial's)."""
    from kinefuse.io.sto import read_sto

    ref = read_sto(mot_path)
    rows = np.searchsorted(times, np.asarray(ref.time) - 1e-6)
    if not np.allclose(times[np.minimum(rows, len(times) - 1)], ref.time, atol=1e-6):
        raise ValueError(f"{mot_path}: times not on the trial's frames")
    return {n: float(np.max(np.abs(q_mot[rows, j] - ref.column(n)))) for j, n in enumerate(names) if n in ref.columns}


def _worst(diff: dict[str, float], units: dict[str, str]) -> str:
    out = []
    for unit, scale, show in (("deg", 1.0, "deg"), ("m", 1000.0, "mm"), ("rad", 1.0, "rad")):
        names = [n for n in diff if units[n] == unit]
        if names:
            n = max(names, key=diff.get)
            out.append(f"{scale * diff[n]:.2e} {show} ({n})")
    return ", ".join(out)


@contextlib.contextmanager
def _no_stdout():
    """Silence file descriptor 1 (``Model::printBasicInfo`` writes there whatever the log level)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def main(trials=("gait2354", "rajagopal"), repeats: int = 5) -> None:
    """Time the solver loop and the whole tool per trial; compare with the tool's and the stored .mot."""
    opensim = _opensim()

    if not available():
        raise SystemExit(f"opensim or the gait2354 data under {DATA} not available")
    print(f"OpenSim {opensim.GetVersion()}; threads: OPENBLAS {os.environ.get('OPENBLAS_NUM_THREADS', '-')}, "
          f"OMP {os.environ.get('OMP_NUM_THREADS', '-')}")
    for name in trials:
        model, trc, setup, stored = TRIALS[name]
        if not all(p.is_file() for p in TRIALS[name]):
            print(f"\n[{name}] data missing, skipped")
            continue
        q, names, times, _ = run_solver(model, trc, setup)
        n = len(times)
        med, lo, hi = frames_per_second(lambda m=model, t=trc, st=setup: run_solver(m, t, st)[3], n, repeats)
        q_mot, units = to_mot_units(q, names, model)
        units = dict(zip(names, units))
        with tempfile.TemporaryDirectory() as tmp, _no_stdout():
            runs = [run_tool(model, trc, setup, tmp) for _ in range(3)]
            d_tool = abs_diff(q_mot, names, times, runs[-1][1])
        d_ref = abs_diff(q_mot, names, times, stored)
        tool_s = [s for s, _ in runs]
        s = statistics.median(tool_s)
        print(f"\n[{name}] {n} frames, {len(names)} coordinates")
        print(f"  solver loop: frames/s median {med:.1f} (min {lo:.1f}, max {hi:.1f}, {repeats} runs)")
        print(f"  whole tool: {s:.2f} s median of {len(tool_s)} (min {min(tool_s):.2f}), {n / s:.1f} frames/s")
        same = max(d_tool.values()) < 1e-6
        print(f"  solver vs tool .mot: max abs diff {_worst(d_tool, units)}" + ("" if same else "  <-- NOT the same"))
        print(f"  solver vs stored {stored.name}: max abs diff {_worst(d_ref, units)}")


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or ("gait2354", "rajagopal"))
