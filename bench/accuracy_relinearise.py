"""The filter's early overconfidence on arm7's calibration, with and without ``relinearise`` (issue 3).

    python bench/accuracy_relinearise.py [--seeds 1,5,6] [--relinearise 0,10,25,10+10] [--duration 8] [--rate 50]

Clean simulated arm7 (pose sensors, calibration drawn from its priors). Prints, per seed and setting, the RMS
over every parameter of error/std at 1, 2, 4 and 8 s (about 1 when the error bars are honest), ``hand.rz``'s
error/std at those times, and the run's seconds. A setting ``B+L`` is ``relinearise = B`` with
``relinearise_lag = L``. The measurements in docs/error_bars.md and
kinefuse.estimation.options (``relinearise``) come from it. Not a speed benchmark: the seconds are one run each.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kinefuse.api import estimate
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from common import relinearise_options  # (bench/, the script's folder, is on sys.path)

TIMES = (1.0, 2.0, 4.0, 8.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,5,6")
    ap.add_argument("--relinearise", default="0,10,25,10+10")
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=50.0)
    a = ap.parse_args()
    model = load_model("arm7")
    print("seed relinearise | parameters' RMS error/std at " + " / ".join(f"{t:g}" for t in TIMES)
          + " s | hand.rz error/std | seconds")
    for seed in (int(s) for s in a.seeds.split(",")):
        sim = simulate(model, SimOptions(duration=a.duration, rate=a.rate, seed=seed))
        truth = lambda n: sim.truth[:, sim.truth_columns.index(n)]  # noqa: E731
        for setting in a.relinearise.split(","):
            t0 = time.perf_counter()
            res = estimate(model, sim.recording, options=relinearise_options(setting))
            seconds = time.perf_counter() - t0
            names = res.output.layout.params.names
            z_params, z_hand = [], []
            for t in TIMES:
                k = min(int(np.searchsorted(sim.time, t - 1e-9)), len(sim.time) - 1)
                z = [(res.value(n)[k] - truth(n)[k]) / res.std(n)[k] for n in names]
                z_params.append(f"{np.sqrt(np.mean(np.square(z))):.2f}")
                z_hand.append(f"{(res.value('hand.rz')[k] - truth('hand.rz')[k]) / res.std('hand.rz')[k]:.2f}")
            print(f"{seed:4d} {setting:>11s} | {' / '.join(z_params)} | {' / '.join(z_hand)} | {seconds:.1f}")


if __name__ == "__main__":
    main()
