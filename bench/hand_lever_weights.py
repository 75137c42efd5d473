"""The cancelling weight of ``parameter_jacobian_at_prediction`` over variants of the hand lever (issue 3).

    python bench/hand_lever_weights.py [--weights 0 0.7 1] [--duration 20] [--part 0 --parts 1]

bench/models/hand_lever.toml (see bench/accuracy_hand_lever.py) with FIN's lever 5, 8 or 12 cm, marker noise 2, 5
or 10 mm, the wrist's range as in the model or halved, seeds 1 and 2 (36 variants), simulated without
miscalibration for 20 s at 60 Hz; per variant and weight, the wrist centre's (``hand.offset.z``) error and
reported std at the end (mm). ``--part k --parts n`` runs every n-th variant from the k-th (to use both cores:
two processes). Measured 2026-12-14: 0 drifts +24 to +48 mm, 1 drifts -11 to -21 mm, 0.7 ends at -5 to +7 mm;
the weight that would cancel, by linear interpolation, is 0.66-0.78.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
from pathlib import Path

from kinefuse.api import estimate
from kinefuse.estimation.options import EstimationOptions
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

MODEL = Path(__file__).with_name("models") / "hand_lever.toml"


def variant(lever: float, noise: float, scale: float):
    text = MODEL.read_text()
    for old, new in (("noise = 0.005", f"noise = {noise!r}"),
                     ("position = [0.08, -0.025, 0.01]", f"position = [{lever!r}, -0.025, 0.01]"),
                     ("range = [[-0.35, 0.5], [-0.7, 0.9]]",
                      f"range = [[{-0.35 * scale!r}, {0.5 * scale!r}], [{-0.7 * scale!r}, {0.9 * scale!r}]]")):
        if old not in text:
            raise SystemExit(f"{MODEL}: expected {old!r} in the model")
        text = text.replace(old, new)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hand_lever.toml"
        path.write_text(text)
        return load_model(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.7, 1.0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--parts", type=int, default=1)
    a = ap.parse_args()
    combos = list(itertools.product((0.05, 0.08, 0.12), (0.002, 0.005, 0.01), (1.0, 0.5), (1, 2)))
    print("hand.offset.z error / std at the end (mm), per weight:", " ".join(f"{w:g}" for w in a.weights))
    for lever, noise, scale, seed in combos[a.part :: a.parts]:
        model = variant(lever, noise, scale)
        sim = simulate(model, SimOptions(duration=a.duration, rate=60.0, seed=seed, miscalibrate=False))
        truth = sim.truth[-1, sim.truth_columns.index("hand.offset.z")]
        cells = []
        for w in a.weights:
            res = estimate(model, sim.recording, options=EstimationOptions(parameter_jacobian_at_prediction=w))
            cells.append(f"{1000 * (res.value('hand.offset.z')[-1] - truth):6.1f} / {1000 * res.std('hand.offset.z')[-1]:3.1f}")
        print(f"lever {lever:.2f} m, noise {1000 * noise:4.1f} mm, range x{scale:g}, seed {seed}:  " + "   ".join(cells),
              flush=True)


if __name__ == "__main__":
    main()
