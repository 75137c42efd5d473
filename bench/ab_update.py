"""An A/B of one of the filter's map_update switches, interleaved in one process (the machine's speed drifts).

    python bench/ab_update.py [--model fullbody] [--seconds 5] [--rounds 6] [--switch chord]

``--switch`` is a keyword of :func:`kinefuse.estimation.update.map_update` that the filter turns on with the
posterior at the prediction (``chord``, ``stop_on_contraction``, ``linearise_last_step``). Each round runs the
filter (the estimator loop, one BLAS thread) on the same simulated trial (seed 1, 100 Hz) with the switch off
and then on; the script prints the median frames/s of each, the LM iterations per frame, and how far the
estimates of the two differ in units of the reported std (median, 95th percentile, largest). This is the
measurement behind the speed notes on issue 5 that compare one switch; the side-by-side with the peers is
``python -m bench``.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
from threadpoolctl import threadpool_limits

import kinefuse.estimation.filter as kf_filter
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="fullbody", help="built-in name or TOML")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--switch", default="chord", choices=("chord", "stop_on_contraction", "linearise_last_step"))
    a = ap.parse_args()
    model = load_model(a.model)
    sim = simulate(model, SimOptions(duration=a.seconds, rate=100.0, seed=1))
    rec = sim.recording
    readings = [rec.values[:, [rec.columns.index(c) for c in s.columns]] for s in model.sensors]
    update = kf_filter.map_update
    # (the contraction stop needs the linearised last step: turning that off turns both off)
    needs = {"linearise_last_step": ("stop_on_contraction",)}.get(a.switch, ())

    def with_switch(on: bool):
        def call(*args, **kw):
            if not on and a.switch in kw:
                kw = {**kw, a.switch: False, **{k: False for k in needs}}
            return update(*args, **kw)
        return call

    fps: dict[bool, list[float]] = {False: [], True: []}
    out = {}
    try:
        with threadpool_limits(1):
            for _ in range(a.rounds):
                for on in (False, True):
                    kf_filter.map_update = with_switch(on)
                    res = kf_filter.run_filter(model.body, model.sensors, rec.time, readings)
                    fps[on].append(len(rec.time) / res.seconds)
                    out[on] = res
    finally:
        kf_filter.map_update = update
    for on in (False, True):
        print(f"{a.switch} {'on ' if on else 'off'}: {statistics.median(fps[on]):7.1f} frames/s median of {a.rounds} "
              f"({min(fps[on]):.1f}-{max(fps[on]):.1f}), {out[on].iterations.mean():.3f} LM iterations per frame")
    d = np.abs(out[True].mean - out[False].mean) / out[False].std
    print(f"estimates on - off, in stds: median {np.median(d):.4f}, 95th percentile {np.quantile(d, 0.95):.4f}, "
          f"largest {d.max():.4f}")


if __name__ == "__main__":
    main()
