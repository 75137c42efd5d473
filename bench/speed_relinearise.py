"""What ``relinearise`` and ``relinearise_lag`` cost, as ratios to the plain filter's time, in one run.

    python bench/speed_relinearise.py [--model fullbody] [--seconds 10] [--rate 60] [--rounds 5] [--settings 0,25,25+10,25+25]

A setting ``B+L`` is ``relinearise = B`` with ``relinearise_lag = L`` (``0``: the plain filter); a trailing ``c``
(``50+25c``) takes ``relinearise_step = "chord"``. Simulated data
(seed 1, calibration drawn from its priors), one BLAS thread, the estimator loop only
(``summary['frames_per_second']``). The settings are run in turn, ``--rounds`` times (interleaved, so that a slow
spell of the machine hits them all), and each one's best round is reported, with its ratio to the first
setting's. This is the measurement behind the costs in kinefuse.estimation.options and docs/error_bars.md.
"""

from __future__ import annotations

import argparse

from threadpoolctl import threadpool_limits

from kinefuse.api import estimate
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from common import relinearise_options  # (bench/, the script's folder, is on sys.path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="fullbody")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--settings", default="0,25,25+10,25+25")
    a = ap.parse_args()
    model = load_model(a.model)
    sim = simulate(model, SimOptions(duration=a.seconds, rate=a.rate, seed=1))
    settings = a.settings.split(",")
    options = {s: relinearise_options(s) for s in settings}
    best = dict.fromkeys(settings, 0.0)
    with threadpool_limits(1):
        for _ in range(a.rounds):
            for s in settings:
                fps = estimate(model, sim.recording, options=options[s]).summary["frames_per_second"]
                best[s] = max(best[s], fps)
    print(f"{a.model}, {len(sim.time)} frames; best of {a.rounds} interleaved rounds")
    print("setting      frames/s   time / the first setting's")
    for s in settings:
        print(f"{s:>10s} {best[s]:10.1f}   {best[settings[0]] / best[s]:5.2f}")


if __name__ == "__main__":
    main()
