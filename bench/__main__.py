"""The benchmark runner: kinefuse and its peers on the same data, in one run, side by side.

    python -m bench [--repeats 5] [--out docs/benchmarks.md] [--quick]

Each method runs in its own process (one BLAS thread, its own peak memory; OpenSim's and ezc3d's bindings never
share a process). The ``--repeats`` are interleaved: round ``k`` runs every method once, each in a fresh process
that first makes one untimed warm-up run (this machine's speed drifts by tens of percent over minutes, and a ratio
of medians taken minutes apart would carry that drift); the table gives the estimator loop's frames per second (median, min, max;
no file I/O, no model loading), kinefuse's ratio to each peer's (the median over the
rounds of the two frames/s in the same round), the process's peak resident
memory, and the accuracy beside the speed. Peers that are not installed (``pip install biorbd``; ``opensim``
from the ``peers`` extra) or data that is absent (``../shared/data``) are listed as skipped, with the reason.
``--quick`` (what CI runs) is one repeat, a 2 s simulation and no OpenSim tool run: a smoke test of the runner,
no timing to read.

Cases:

* ``gait2354_walk`` (OpenSim's scaled model, 151 frames at 60 Hz, 31 markers in use): kinefuse's filter with
  ``--calibration off --ik-setup`` (the problem biorbd's EKF and OpenSim's IK solve) and with calibration on
  (offsets and placements estimated, about 150 parameters; no peer does this); biorbd's ``KalmanReconsMarkers``
  and least-squares IK on the same model as bioMod; OpenSim's ``InverseKinematicsSolver`` loop and its whole
  ``InverseKinematicsTool``. Accuracy: per-frame marker RMS (OpenSim's ``marker_error_RMS``, the markers the IK
  setup uses) averaged over frames, and the largest RMS difference of hip, knee and ankle flexion from OpenSim
  4.6's IK.
* simulated ``arm7`` and ``fullbody`` (kinefuse alone: nobody else estimates their calibration), 10 s at 100 Hz.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = Path(os.environ.get("KINEFUSE_DATA", HERE.parents[1] / "shared" / "data"))
G = DATA / "gait2354_walk"
FLEXION = ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l")

#: method -> (tool, case, what it does)
METHODS = {
    "kinefuse-off": ("kinefuse", "gait2354", "filter, --calibration off --ik-setup"),
    "kinefuse-all": ("kinefuse", "gait2354", "filter, calibration on (offsets and placements) --ik-setup"),
    "biorbd-ekf": ("biorbd", "gait2354", "KalmanReconsMarkers (EKF)"),
    "biorbd-ik": ("biorbd", "gait2354", "InverseKinematics, least squares"),
    "opensim-solver": ("opensim", "gait2354", "InverseKinematicsSolver loop"),
    "opensim-tool": ("opensim", "gait2354", "InverseKinematicsTool, whole (loading, writing)"),
    "kinefuse-startup": ("kinefuse", "gait2354", "start-up: import, .osim model build, first frame (s)"),
    "kinefuse-arm7": ("kinefuse", "arm7 simulated", "filter, calibration on"),
    "kinefuse-fullbody": ("kinefuse", "fullbody simulated", "filter, calibration on"),
}


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _window(times: np.ndarray) -> np.ndarray:
    """The frames of ``times`` that OpenSim's reference run solved (0.4-1.6 s of the walk)."""
    from kinefuse.io.sto import read_sto

    ref = read_sto(G / "subject01_walk1_ik_osim46.mot")
    return np.array([int(np.argmin(np.abs(np.asarray(times) - t))) for t in ref.time])


def _flexion_vs_opensim(values: dict[str, np.ndarray], times: np.ndarray) -> float:
    """The largest RMS difference (deg) of hip, knee and ankle flexion from OpenSim 4.6's IK (its frames)."""
    from kinefuse.io.sto import read_sto

    ref = read_sto(G / "subject01_walk1_ik_osim46.mot")
    idx = _window(times)
    return max(float(np.sqrt(np.mean((np.degrees(values[c][idx]) - ref.column(c)) ** 2))) for c in FLEXION)


def _kinefuse_gait(calibration: str, repeats: int) -> dict:
    from kinefuse.analysis.markers import marker_error_rms
    from kinefuse.api import estimate

    fps, res = [], None
    for _ in range(repeats):
        res = estimate(G / "subject01_simbody.osim", G / "subject01_walk1.trc", calibration=calibration,
                       ik_setup=G / "subject01_Setup_IK.xml")
        fps.append(res.summary["frames_per_second"])
    used = [s.name for s in res.model.sensors if s.kind == "marker"]
    _, err = res.marker_errors(G / "subject01_walk1.trc", used)
    values = {c: res.value(next(n for n in res.names if n.endswith("." + c))) for c in FLEXION}
    return {"frames": len(res.time), "fps": fps, "marker_rms": float(np.mean(marker_error_rms(err[_window(res.time)]))),
            "flexion": _flexion_vs_opensim(values, res.time), "states": res.output.layout.size}


def _kinefuse_sim(name: str, repeats: int, seconds: float) -> dict:
    from kinefuse.api import estimate
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model(name)
    sim = simulate(model, SimOptions(duration=seconds, rate=100.0, seed=1))
    fps = [estimate(model, sim.recording).summary["frames_per_second"] for _ in range(repeats)]
    res = estimate(model, sim.recording)
    return {"frames": len(sim.time), "fps": fps, "states": res.output.layout.size,
            "marker_rms": res.summary.get("marker_rms")}


def _biorbd(method: str, repeats: int) -> dict:
    sys.path.insert(0, str(HERE))
    import peer_biorbd as pb

    from kinefuse.io.trc import read_trc

    if not pb.available():
        return {"skipped": "biorbd is not installed (pip install biorbd) or the bioMod is absent"}
    model = pb.load()
    rec, meta = read_trc(pb.TRC)
    markers = pb.marker_array(model, rec)
    run = (lambda: pb.run_kalman(model, markers, meta.rate)) if method == "ekf" else (lambda: pb.run_ik(model, markers))
    runs = [run() for _ in range(repeats)]
    q = runs[-1][0]
    names = [pb.osim_name(d) for d in pb.coordinate_names(model)]
    values = {c: q[:, names.index(c)] for c in FLEXION}
    return {"frames": rec.nframes, "fps": [rec.nframes / s for _, s in runs],
            "marker_rms": float(np.mean(pb.marker_rms(model, q, markers)[_window(rec.time)])),
            "flexion": _flexion_vs_opensim(values, rec.time)}


def _opensim(method: str, repeats: int) -> dict:
    sys.path.insert(0, str(HERE))
    try:
        import peer_opensim as po
    except ImportError:
        return {"skipped": "bench/peer_opensim.py is not there"}
    if not po.available():
        return {"skipped": "opensim is not installed (pip install -e '.[peers]') or the data are absent"}
    from kinefuse.io.sto import read_sto

    model, trc, setup = G / "subject01_simbody.osim", G / "subject01_walk1.trc", G / "subject01_Setup_IK.xml"
    errors = read_sto(G / "subject01_walk1_ik_marker_errors.sto").column("marker_error_RMS")
    if method == "solver":
        runs = [po.run_solver(model, trc, setup) for _ in range(repeats)]
        q, names, times, _ = runs[-1]
        values = {c: np.asarray(q)[:, list(names).index(c)] for c in FLEXION}
        return {"frames": len(times), "fps": [len(times) / r[3] for r in runs],
                "marker_rms": float(np.mean(errors)), "flexion": _flexion_vs_opensim(values, np.asarray(times))}
    import tempfile

    secs = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            s, _ = po.run_tool(model, trc, setup, Path(tmp))
            secs.append(s)
    from kinefuse.io.trc import read_trc

    frames = read_trc(trc)[0].nframes  # (the tool runs over the whole trial)
    return {"frames": frames, "fps": [frames / s for s in secs], "marker_rms": float(np.mean(errors)),
            "flexion": None}  # (the solver's answer: the row above)


def _startup(frame_file: Path) -> dict:
    """Seconds from a fresh process's first kinefuse import to the first frame's estimate (model from .osim)."""
    t0 = time.perf_counter()
    import kinefuse

    res = kinefuse.estimate(kinefuse.load_model(G / "subject01_simbody.osim"), frame_file, calibration="off")
    seconds = time.perf_counter() - t0
    assert len(res.time) == 1
    return {"frames": 1, "seconds": seconds}


def _one_frame_trc(path: Path) -> Path:
    """The walk's first frame as a TRC file of its own (header updated)."""
    lines = (G / "subject01_walk1.trc").read_text().splitlines()
    head, rows = lines[:5], [r for r in lines[5:] if r.strip()][:1]
    cells = head[2].split("\t")
    cells[2] = cells[7] = "1"  # NumFrames, OrigNumFrames
    head[2] = "\t".join(cells)
    path.write_text("\n".join(head + rows) + "\n")
    return path


def run_one(method: str, repeats: int, quick: bool, warmup: bool = False) -> dict:
    """One method in this process: its measurements as a dict (``fps``: one per repeat; with ``warmup`` one run
    more is made first and left out)."""
    out = _run_one(method, repeats + warmup, quick)
    if warmup and "fps" in out:
        out["fps"] = out["fps"][1:]
    return out


def _run_one(method: str, repeats: int, quick: bool) -> dict:
    tool, case, _ = METHODS[method]
    if case == "gait2354" and not G.is_dir():
        return {"skipped": f"no shared data at {DATA}"}
    if method == "kinefuse-startup":
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            out = _startup(_one_frame_trc(Path(tmp) / "first.trc"))
    elif method.startswith("kinefuse-") and case == "gait2354":
        out = _kinefuse_gait("off" if method == "kinefuse-off" else "all", repeats)
    elif method in ("kinefuse-arm7", "kinefuse-fullbody"):
        out = _kinefuse_sim(method.split("-")[1], repeats, 2.0 if quick else 10.0)
    elif tool == "biorbd":
        out = _biorbd(method.split("-")[1], repeats)
    elif quick and method == "opensim-tool":
        out = {"skipped": "--quick"}
    else:
        out = _opensim(method.split("-")[1], repeats)
    out["peak_mib"] = _peak_mib()
    return out


def _child(method: str, repeats: int, quick: bool, warmup: bool = False) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(HERE / "__main__.py"), "--one", method, "--repeats", str(repeats)] + (
        ["--quick"] if quick else []) + (["--warmup"] if warmup else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"skipped": f"failed: {tail[:160]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _merge(method: str, runs: list[dict]) -> dict:
    """One method's rounds as one result: every round's frames/s (or start-up seconds), the largest peak memory,
    the accuracy of the last round (the same in every round)."""
    skipped = next((r for r in runs if "skipped" in r), None)
    if skipped:
        return skipped
    if method == "kinefuse-startup":
        return {"frames": 1, "startup": [r["seconds"] for r in runs], "peak_mib": max(r["peak_mib"] for r in runs)}
    return {**runs[-1], "fps": [f for r in runs for f in r["fps"]], "peak_mib": max(r["peak_mib"] for r in runs)}


def _fmt(v, spec: str, none: str = "") -> str:
    return none if v is None else format(v, spec)


def table(results: dict[str, dict]) -> list[str]:
    """The markdown table of the results (ratios: the median over the rounds of kinefuse's frames/s over the
    peer's in the same round, run seconds apart: a ratio of the two medians would carry the machine's drift
    between the rounds)."""
    base = {c: results[m]["fps"] for m, c in (("kinefuse-off", "off"), ("kinefuse-all", "all"))
            if "fps" in results.get(m, {})}
    rows = ["| method | case | what | frames | frames/s median (min-max) | kinefuse off / all ÷ it "
            "| peak MiB | marker RMS mm | flexion vs OpenSim deg |", "|---|---|---|---|---|---|---|---|---|"]
    for m, r in results.items():
        tool, case, what = METHODS[m]
        if "skipped" in r:
            rows.append(f"| {m} | {case} | {what} | | skipped: {r['skipped']} | | | | |")
            continue
        if "startup" in r:
            t = r["startup"]
            rows.append(f"| {m} | {case} | {what} | 1 | {statistics.median(t):.2f} s ({min(t):.2f}-{max(t):.2f}) | "
                        f"| {r['peak_mib']:.0f} | | |")
            continue
        med = statistics.median(r["fps"])
        ratio = ""
        if case == "gait2354" and base and not m.startswith("kinefuse"):
            ratio = " / ".join(f"{statistics.median(np.divide(base[k], r['fps'])):.2f}" for k in ("off", "all")
                               if k in base and len(base[k]) == len(r["fps"]))
        rms = r.get("marker_rms")
        rows.append(f"| {m} | {case} | {what} | {r['frames']} | {med:.1f} ({min(r['fps']):.1f}-{max(r['fps']):.1f}) "
                    f"| {ratio} | {r['peak_mib']:.0f} | {_fmt(None if rms is None else 1000 * rms, '.2f')} "
                    f"| {_fmt(r.get('flexion'), '.2f')} |")
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="write the table as markdown here (docs/benchmarks.md)")
    ap.add_argument("--quick", action="store_true", help="one repeat, short simulations: a smoke test")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--warmup", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(run_one(a.one, a.repeats, a.quick, a.warmup)))
        return
    repeats = 1 if a.quick else a.repeats
    t0 = time.perf_counter()
    runs: dict[str, list[dict]] = {m: [] for m in METHODS}
    for _ in range(repeats):  # round-robin: every method once per round, each in a fresh process
        for m in METHODS:
            if runs[m] and "skipped" in runs[m][0]:
                continue
            # (the start-up is what a fresh process pays once: no warm-up there)
            runs[m].append(_child(m, 1, a.quick, warmup=not a.quick and m != "kinefuse-startup"))
    results = {m: _merge(m, rs) for m, rs in runs.items()}
    for m, r in results.items():
        if "startup" in r:
            print(f"{m:18s} {statistics.median(r['startup']):8.2f} s", flush=True)
            continue
        print(f"{m:18s} " + (f"skipped: {r['skipped']}" if "skipped" in r else
                              f"{statistics.median(r['fps']):8.1f} frames/s  peak {r['peak_mib']:.0f} MiB"), flush=True)
    rows = table(results)
    print("\n".join(rows))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(_page(rows, repeats, a.quick, time.perf_counter() - t0))
        print(f"wrote {a.out}")


def _page(rows: list[str], repeats: int, quick: bool, seconds: float) -> str:
    import kinefuse

    cmd = "python -m bench" + (" --quick" if quick else f" --repeats {repeats}") + " --out docs/benchmarks.md"
    return "\n".join([
        "# Benchmarks: kinefuse beside its peers",
        "",
        f"Written by `{cmd}` on {datetime.date.today().isoformat()} (kinefuse {kinefuse.__version__}, python "
        f"{platform.python_version()}, {platform.machine()}, {os.cpu_count()} CPUs, one BLAS thread per process, "
        f"{repeats} repeat(s) per method, {seconds:.0f} s in all). Every method ran in its own process in this one "
        "run, the repeats interleaved (round k ran every method once, each in a fresh process after one untimed "
        "warm-up run); frames/s is the estimator loop (no file I/O, no model loading) except for `opensim-tool`, the whole "
        "tool as a user runs it, and `kinefuse-startup`, seconds from a fresh process's `import kinefuse` to the first "
        "frame's estimate (the .osim model read and built; median of fresh processes). `kinefuse off / all ÷ it` is the median over the rounds of kinefuse's frames/s "
        "(calibration off, on) over the peer's in the same round. Marker RMS: per frame, the RMS over the markers of the model-to-measured distance, "
        "averaged over the frames OpenSim's reference run solved (0.4-1.6 s; OpenSim's `marker_error_RMS`, its rows "
        "show that stored run). "
        "Flexion: the largest RMS difference of hip, knee and ankle flexion from OpenSim 4.6's IK.",
        "",
        *rows,
        "",
        "Rerun it with the command above (`--quick` is the CI smoke run: no timing to read). biorbd has no "
        "marker weights, so its fit is not OpenSim's problem: see `bench/peer_biorbd.py`.",
        "",
    ])


if __name__ == "__main__":
    main()
