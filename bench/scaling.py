"""How the filter's cost grows with the number of coordinates, readings and states (issue 5, item 1c).

    python bench/scaling.py [--frames 300] [--repeats 3] [--out FILE]

Simulated trials (kinefuse's simulator, seed 1, 100 Hz) of models from small to large: the hand lever
(bench/models/hand_lever.toml), the paper's arm (arm7, pose sensors), and the built-in fullbody with every 3rd,
every 2nd and all 39 markers, each with ``--calibration off`` and with calibration on. For each: the number of
coordinates n, reading components per frame m, states (3n plus the estimated parameters), the mean number of
Levenberg-Marquardt iterations per frame, and the filter's
frames/s (the estimator loop without file I/O, one BLAS thread; median of ``--repeats`` runs, each in this
process). Prints a Markdown table (and writes it to ``--out``).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import platform
import statistics
from pathlib import Path

from threadpoolctl import threadpool_limits

from kinefuse.api import estimate
from kinefuse.estimation.options import EstimationOptions
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

HAND_LEVER = Path(__file__).with_name("models") / "hand_lever.toml"


def cases():
    """(label, model) from small to large."""
    yield "hand lever (5 markers)", load_model(HAND_LEVER)
    yield "arm7 (4 pose sensors)", load_model("arm7")
    full = load_model("fullbody")
    markers = [s for s in full.sensors if s.kind == "marker"]
    for step in (3, 2, 1):
        keep = tuple(markers[::step])
        yield f"fullbody ({len(keep)} markers)", dataclasses.replace(full, sensors=keep)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    lines = ["| model | coordinates n | readings m | calibration | states | LM iterations / frame | frames/s (median) |",
             "|---|---|---|---|---|---|---|"]
    with threadpool_limits(1):
        for label, model in cases():
            sim = simulate(model, SimOptions(duration=a.frames / 100.0, rate=100.0, seed=1))
            m = sum(s.tangent_dim for s in model.sensors)
            for calibration in ("off", "all"):
                fps, states, iters = [], 0, 0.0
                for _ in range(a.repeats):
                    res = estimate(model, sim.recording, options=EstimationOptions(calibration=calibration))
                    fps.append(res.summary["frames_per_second"])
                    states = res.output.layout.size
                    iters = float(res.output.iterations.mean())
                lines.append(f"| {label} | {model.body.ncoords} | {m} | {calibration} | {states} | "
                             f"{iters:.1f} | {statistics.median(fps):.1f} |")
                print(lines[-1], flush=True)
    head = (f"# Filter cost against model size\n\nWritten by `python bench/scaling.py --frames {a.frames} --repeats "
            f"{a.repeats} --out {a.out}` on {datetime.date.today()} (python {platform.python_version()}, one BLAS "
            "thread). Simulated trials at 100 Hz (seed 1); frames/s is the filter's estimator loop. The cost "
            "follows the state size and the number of Levenberg-Marquardt iterations: a frame with about as many "
            "reading components as coordinates (fullbody with 13 markers) takes more iterations.\n\n")
    text = head + "\n".join(lines) + "\n"
    if a.out:
        a.out.write_text(text)


if __name__ == "__main__":
    main()
