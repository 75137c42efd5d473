"""Where a filter frame's time goes (issue 5): the estimator loop under cProfile, per frame.

    python bench/profile_frame.py [CASE ...] [--seconds 5] [--top 15]

CASE is ``gait2354-off`` or ``gait2354-all`` (the shared walking trial with the scaled model and its IK setup,
``--calibration off`` or on; needs ../shared/data) or a built-in model, ``arm7`` or ``fullbody`` (simulated, 100
Hz, ``--seconds`` long, seed 1). Default: all four. For each it prints the frames/s without the profiler (the
best of three runs, one BLAS thread), then, under the profiler, per frame:

- the parts of the filter's frame: ``measure`` (every evaluation of the readings and their Jacobian), within it
  the compiled evaluation (estimation/compiled.py: frames of the built-in sensor types) and, for other frames,
  the forward kinematics and the stacking, the gate (one ``measure`` at the prediction, ``H P̃``, each reading's
  test, compiled), the update (``map_update``: its evaluations and its algebra, within it the Woodbury
  posterior), the blockwise products ``H P̃`` and ``H D`` wherever they are made (``update.times_P``), the
  prediction and the reported stds: calls per frame, inclusive ms per frame;
- the functions with the most time of their own (ms per frame; a function's own time includes the array
  operators it applies, which the profiler does not see as calls: ``map_update``'s own time is mostly its
  matrix products).

The profiler adds its own cost to every Python call, so the ms here are larger than the loop's own (compare the
frames/s line); the shares are what to read. This is the profile behind the issue notes' "what limits it".
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
from pathlib import Path

from kinefuse.api import estimate

DATA = Path(os.environ.get("KINEFUSE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
G = DATA / "gait2354_walk"

#: (label, module file suffix, function name): the parts of a frame, as cProfile names them
PARTS = (
    ("measure (every evaluation)", "estimation/filter.py", "measure"),
    ("  compiled (the built-in sensors)", "estimation/compiled.py", "evaluate"),
    ("  forward kinematics (other frames)", "model/kinematics.py", "forward"),
    ("  sensors and stacking (other frames)", "estimation/assemble.py", "stack"),
    ("gate (incl. one measure)", "estimation/filter.py", "_gate"),
    ("  each reading's NIS, compiled", "estimation/dense.py", "block_nis"),
    ("update (incl. its measures)", "estimation/update.py", "map_update"),
    ("  posterior P̃ − BᵀB (Woodbury)", "estimation/update.py", "woodbury_posterior"),
    ("H P̃, H D blockwise (all calls)", "estimation/update.py", "times_P"),
    ("prediction", "estimation/process.py", "predict"),
    ("reported stds", "estimation/filter.py", "report"),
    ("the whole loop", "estimation/filter.py", "run_filter"),
)


def runner(case: str, seconds: float):
    """``() -> Result`` for ``case`` (the model and recording built once, outside the timing)."""
    if case.startswith("gait2354-"):
        if not G.is_dir():
            raise SystemExit(f"{case}: no shared data at {G}")
        calibration = {"gait2354-off": "off", "gait2354-all": "all"}[case]
        return lambda: estimate(G / "subject01_simbody.osim", G / "subject01_walk1.trc", calibration=calibration,
                                ik_setup=G / "subject01_Setup_IK.xml")
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model(case)
    sim = simulate(model, SimOptions(duration=seconds, rate=100.0, seed=1))
    return lambda: estimate(model, sim.recording)


def profile(case: str, seconds: float, top: int) -> None:
    run = runner(case, seconds)
    first = run()
    frames = len(first.time)
    fps = max(run().summary["frames_per_second"] for _ in range(3))
    print(f"\n{case}: {frames} frames, {first.output.layout.size} states, {fps:.1f} frames/s without the profiler "
          f"({1000 / fps:.2f} ms a frame), {first.summary['iterations_per_frame']:.2f} LM iterations a frame")
    prof = cProfile.Profile()
    prof.enable()
    run()
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, name): (primitive calls, calls, own s, inclusive s, callers)}
    print(f"  {'part':38s} {'calls/frame':>11s} {'ms/frame':>9s}")
    for label, suffix, name in PARTS:
        rows = [v for (f, _, n), v in stats.items() if n == name and f.replace(os.sep, "/").endswith(suffix)]
        if rows:
            calls, inclusive = sum(r[1] for r in rows), sum(r[3] for r in rows)
            per = "" if name == "run_filter" else f"{calls / frames:.2f}"
            print(f"  {label:38s} {per:>11s} {1000 * inclusive / frames:9.3f}")
    print(f"  the {top} functions with the most time of their own (ms/frame):")
    own = sorted(stats.items(), key=lambda kv: -kv[1][2])[:top]
    for (f, line, name), (_, calls, tt, _, _) in own:
        where = f"{Path(f).parent.name}/{Path(f).name}:{line}" if f != "~" else "(built-in)"
        print(f"    {1000 * tt / frames:7.3f}  {calls / frames:6.2f} calls  {name}  {where}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=["gait2354-off", "gait2354-all", "arm7", "fullbody"])
    ap.add_argument("--seconds", type=float, default=5.0, help="length of the simulated trials (s)")
    ap.add_argument("--top", type=int, default=15)
    a = ap.parse_args()
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        for case in a.cases:
            profile(case, a.seconds, a.top)


if __name__ == "__main__":
    main()
