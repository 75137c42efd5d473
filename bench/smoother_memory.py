"""The smoother's time and peak memory with every frame's covariance kept and with checkpoints (its memory item).

    python bench/smoother_memory.py [--model fullbody] [--duration 20] [--rate 60] [--seed 1]

Simulates one trial, then runs ``--method smoother`` on it twice, each in a fresh process (one BLAS thread):
once keeping every frame's covariance (``STORE_BYTES`` raised above the trial's need) and once checkpointed
(``STORE_BYTES`` set to 0, so the forward pass keeps the state at every K-th frame and the backward pass runs
each segment again). Prints each run's wall time of the estimate (the filter and the smoother's passes; not the
simulation or file I/O), the process's peak resident memory, and whether the two estimates are the same floats.
Not a unit test: the suite checks the equality on a short trial (tests/test_smoother.py).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _child(args: argparse.Namespace) -> None:
    from kinefuse.api import estimate
    from kinefuse.estimation import smoother
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model(args.model)
    sim = simulate(model, SimOptions(duration=args.duration, rate=args.rate, seed=args.seed))
    smoother.STORE_BYTES = 0.0 if args.mode == "checkpointed" else float("inf")
    smoother.MAX_BYTES = float("inf")
    t = time.perf_counter()
    res = estimate(model, sim.recording, method="smoother")
    seconds = time.perf_counter() - t
    np.save(args.save, np.concatenate([res.output.mean, res.output.std], axis=1))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux
    T, N, g = len(sim.time), res.output.layout.size, res.output.layout.G.shape[1]
    print(json.dumps({"seconds": seconds, "peak_mib": peak, "frames": T, "states": N, "held": g,
                      "segment": smoother._segment(T, N, g)[0] if args.mode == "checkpointed" else 0}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="fullbody")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--save", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.mode:
        _child(a)
        return
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("every frame", "checkpointed"):
            save = str(Path(tmp) / f"{mode[:5]}.npy")
            cmd = [sys.executable, __file__, "--model", a.model, "--duration", str(a.duration), "--rate",
                   str(a.rate), "--seed", str(a.seed), "--mode", mode, "--save", save]
            out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
            rows[mode] = json.loads(out.stdout.strip().splitlines()[-1]) | {"values": np.load(save)}
    same = np.array_equal(rows["every frame"]["values"], rows["checkpointed"]["values"])
    r0 = rows["every frame"]
    print(f"{a.model}, {a.duration:g} s at {a.rate:g} Hz (seed {a.seed}): {r0['frames']} frames, {r0['states']} "
          f"states, {r0['held']} held combinations")
    for mode, r in rows.items():
        seg = f", segments of {r['segment']} frames" if r["segment"] else ""
        print(f"  {mode:12s} {r['seconds']:7.1f} s  peak {r['peak_mib']:7.0f} MiB{seg}")
    print(f"  the same floats: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
