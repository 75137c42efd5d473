"""Frames per second of the filter on the built-in models (simulated data), in one run.

    python bench/speed_filter.py [--seconds 10] [--rate 100]

Times the estimator loop only (``summary['frames_per_second']``: not file I/O, not the model analysis),
one BLAS thread. No peer is run here yet: a side-by-side comparison with biorbd's Kalman filter on the same
model belongs to the benchmarks issue; these numbers are kinefuse's own, as ratios between its models.
"""

from __future__ import annotations

import argparse
import platform

from kinefuse.api import estimate
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=100.0)
    a = ap.parse_args()
    print(f"python {platform.python_version()} on {platform.machine()}, {a.seconds:g} s at {a.rate:g} Hz")
    rows = []
    for name in ("arm7", "fullbody"):
        model = load_model(name)
        sim = simulate(model, SimOptions(duration=a.seconds, rate=a.rate, seed=1))
        res = estimate(model, sim.recording)
        lay = res.output.layout
        rows.append((name, lay.size, res.summary["frames_per_second"], res.summary["iterations_per_frame"]))
    base = rows[0][2]
    for name, n, fps, it in rows:
        print(f"{name:9s} states {n:4d}  {fps:7.1f} frames/s  ({fps / base:.2f} x arm7)  {it:.2f} LM iterations/frame")


if __name__ == "__main__":
    main()
