"""Accuracy and consistency of the filter on the built-in fullbody model from markers only (simulated).

    python bench/accuracy_fullbody.py [--duration 20] [--rate 60] [--seed 1] [--no-miscalibration] [--model fullbody]
                                       [--method filter|smoother] [--held-at-truth] [key=value ...]

Prints, per rotational coordinate, the RMSE over the second half (deg), error/std and the mean reported std
(deg), the marker-placement error of the prior and of the final estimate, and the parameters whose error/std
exceeds 2. This is the measurement behind the fullbody notes on issue 3 and docs/error_bars.md (not a speed
benchmark).
"""

from __future__ import annotations

import argparse

import numpy as np

from kinefuse.api import estimate
from kinefuse.estimation.options import EstimationOptions
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from common import option_value  # (bench/, the script's folder, is on sys.path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-miscalibration", action="store_true")
    ap.add_argument("--method", default="filter", choices=("filter", "smoother"))
    ap.add_argument("--held-at-truth", action="store_true",
                    help="set the combinations no data can determine (held at their prior) to their true values: "
                         "what is left is the estimator's own error")
    ap.add_argument("--model", default="fullbody", help="built-in name or TOML (a variant of fullbody)")
    ap.add_argument("overrides", nargs="*", help="EstimationOptions overrides, key=value (the filter and smoother)")
    a = ap.parse_args()
    opts = EstimationOptions(**{k: option_value(v) for k, v in (o.split("=", 1) for o in a.overrides)})
    model = load_model(a.model)
    sim = simulate(model, SimOptions(duration=a.duration, rate=a.rate, seed=a.seed,
                                     miscalibrate=not a.no_miscalibration))
    if a.held_at_truth:
        res = _held_at_truth(model, sim, a.method)
    else:
        res = estimate(model, sim.recording, method=a.method, options=opts)
    truth = lambda n: sim.truth[:, sim.truth_columns.index(n)]  # noqa: E731
    late = sim.time >= sim.time[-1] / 2
    body = model.body
    print(f"{len(sim.time)} frames, {res.summary['frames_per_second']:.0f} frames/s, "
          f"{res.summary['iterations_per_frame']:.2f} LM iterations per frame")
    print("coordinate: RMSE over the second half (deg) / error/std / mean reported std (deg)")
    for c in body.coord_names:
        if body.coord_translational[body.coord_index(c)]:
            continue
        e = res.value(c) - truth(c)
        print(f"  {c:18s} {np.degrees(np.sqrt(np.mean(e[late] ** 2))):6.2f} / "
              f"{np.sqrt(np.mean((e / res.std(c))[late] ** 2)):5.2f} / {np.degrees(np.mean(res.std(c)[late])):5.2f}")
    names = res.output.layout.params.names
    pos = [n for n in names if ".position." in n]
    prior = np.array([model.sensor(n.split(".")[0]).mean["xyz".index(n[-1])] - truth(n)[0] for n in pos])
    end = np.array([res.value(n)[-1] - truth(n)[-1] for n in pos])
    print(f"marker placement RMS error: prior {1000 * np.sqrt(np.mean(prior ** 2)):.1f} mm, "
          f"end {1000 * np.sqrt(np.mean(end ** 2)):.1f} mm")
    # per marker (the length of its placement error), and without the markers alone on their segment (a hand's
    # FIN: its lever is what the filter's calibration drifts along, docs/error_bars.md)
    markers = sorted({n.split(".")[0] for n in pos})
    length = lambda e: {m: 1000 * np.sqrt(sum(e[pos.index(f"{m}.position.{c}")] ** 2 for c in "xyz"))  # noqa: E731
                        for m in markers}
    p0, p1 = length(prior), length(end)
    worse = sorted((m for m in markers if p1[m] > p0[m]), key=lambda m: p0[m] - p1[m])
    print(f"markers ending further from the truth than their prior: {len(worse)} of {len(markers)}: "
          + ", ".join(f"{m} {p0[m]:.1f} -> {p1[m]:.1f} mm" for m in worse))
    segment_of = {s.name: s.segment for s in model.sensors}
    alone = [m for m in markers if sum(segment_of[o] == segment_of[m] for o in markers) == 1]
    rest = [pos.index(n) for n in pos if n.split(".")[0] not in alone]
    print(f"without the markers alone on their segment ({', '.join(alone)}): prior "
          f"{1000 * np.sqrt(np.mean(prior[rest] ** 2)):.1f} mm, end {1000 * np.sqrt(np.mean(end[rest] ** 2)):.1f} mm")
    z = {n: float(np.sqrt(np.mean(((res.value(n) - truth(n)) / res.std(n))[late] ** 2))) for n in names}
    over = {n: round(v, 1) for n, v in sorted(z.items(), key=lambda kv: -kv[1]) if v > 2}
    print(f"parameters with error/std > 2: {len(over)} of {len(names)}: {over}")


def _held_at_truth(model, sim, method):
    """Estimate with the prior means moved so that every held combination (layout.G) equals the truth's."""
    from dataclasses import replace

    from kinefuse.api import Result
    from kinefuse.estimation.filter import build_layout, run_filter
    from kinefuse.estimation.options import EstimationOptions
    from kinefuse.estimation.smoother import run_smoother
    from kinefuse.io.bind import bind

    opts = EstimationOptions()
    layout = build_layout(model.body, model.sensors, opts)
    pi = layout.params
    true0 = np.array([sim.truth[0, sim.truth_columns.index(n)] for n in pi.names])
    w = (true0 - pi.mean) / pi.std
    alpha = np.linalg.lstsq(layout.G, w, rcond=None)[0] if layout.G.shape[1] else np.zeros(0)
    layout = replace(layout, params=replace(pi, mean=pi.mean + pi.std * (layout.G @ alpha)))
    print(f"held combinations moved to the truth: {len(alpha)} (|alpha| = {np.linalg.norm(alpha):.2f} prior stds)")
    run = run_smoother if method == "smoother" else run_filter
    out = run(model.body, model.sensors, sim.recording.time, bind(model, sim.recording), opts, layout=layout)
    return Result(model, out, method)


if __name__ == "__main__":
    main()
