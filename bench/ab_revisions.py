"""Two revisions of kinefuse side by side on one simulated model, interleaved (the machine's speed drifts by 20 %
and more over minutes: numbers from different runs do not compare, ratios within one run do).

    python bench/ab_revisions.py BASE [OTHER] [--model fullbody] [--seconds 5] [--rounds 4]

``BASE`` and ``OTHER`` (default ``HEAD``) are git revisions of this repository; each is checked out in a
temporary worktree (removed at the end) and run from its own ``src/`` in fresh processes, one BLAS thread each:
first one untimed run per revision (a fresh worktree compiles its numba kernels), then ``--rounds`` rounds of
one process per revision in turn, each the best of 3 runs of ``kinefuse.estimate`` on the same simulated trial
(seed 1, 100 Hz, calibration on; the estimator loop's ``summary['frames_per_second']``). Prints every round and
the median over the rounds of OTHER's frames/s over BASE's. This is the measurement behind the issue notes' "the
same-window A/B"; the side-by-side with the peers is ``python -m bench``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import sys
from kinefuse.api import estimate
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate
model = load_model(sys.argv[1])
sim = simulate(model, SimOptions(duration=float(sys.argv[2]), rate=100, seed=1))
print(max(estimate(model, sim.recording).summary["frames_per_second"] for _ in range(int(sys.argv[3]))))
"""


def _fps(tree: Path, model: str, seconds: float, runs: int) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", CHILD, model, str(seconds), str(runs)], env=env, check=True,
                         capture_output=True, text=True, cwd=tree)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base")
    ap.add_argument("other", nargs="?", default="HEAD")
    ap.add_argument("--model", default="fullbody")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="kinefuse-ab-") as tmp:
        trees = []
        for i, rev in enumerate((a.base, a.other)):
            tree = Path(tmp) / f"rev{i}"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), rev], check=True)
            trees.append(tree)
        try:
            for tree in trees:
                _fps(tree, a.model, 0.2, 1)  # (the kernels compiled or loaded, outside the rounds)
            ratios = []
            print(f"{a.model}, {a.seconds:g} s at 100 Hz; frames/s, best of 3 runs per process")
            for k in range(a.rounds):
                base, other = (_fps(tree, a.model, a.seconds, 3) for tree in trees)
                ratios.append(other / base)
                print(f"round {k + 1}: {a.base} {base:7.1f}   {a.other} {other:7.1f}   ratio {other / base:.2f}",
                      flush=True)
            print(f"median ratio {a.other} / {a.base}: {statistics.median(ratios):.2f}")
        finally:
            for tree in trees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)


if __name__ == "__main__":
    main()
