"""The hand-lever drift of issue 3 in five seconds: a one-marker hand on a two-axis wrist (bench/models/hand_lever.toml).

    python bench/accuracy_hand_lever.py [--duration 20] [--seed 1] [--noise 0.005] [--method filter|smoother] [--wrist-centre-known]
                                        [--posterior-mean [--terms both|curvature|jacobian]] [key=value ...]

Simulated with no miscalibration (the priors' means are the truth), estimated with the filter; prints the error
and reported std (mm, mrad) of FIN's lever, the wrist centre and the wrist angles at six times, and error/std over
the second half. ``key=value`` pairs are EstimationOptions overrides (e.g. ``max_iterations=1``).
Measured on 2026-12-14 (seed 1, 20 s, 60 Hz): FIN.position.x drifts to +38 mm with a reported std of 2.4 mm
(error/std 13) at 5 mm noise, +20 mm at 1 mm noise, -8 mm at 0.01 mm; with the wrist centre known (offset_std 0)
there is no drift (error/std 0.3). With ``parameter_jacobian_at_prediction=0.7`` (an experimental option, see
kinefuse.estimation.options) it is -0.0 mm, error/std 0.23 (seeds 2-5: 0.2-1.5); with 1.0 (the prediction's
Jacobian alone) -16 mm, as the EKF (``max_iterations=1``).

``--posterior-mean`` (an experiment, not an estimator option): after each frame's update the filter's estimate is
moved from the MAP to the posterior mean of that frame's problem, by the Laplace expansion ``x̄ − x̂ = −½ Σ t``,
``t_j = Σ_kl ∂³E/∂x_j∂x_k∂x_l Σ_kl`` (``E`` the frame's cost, ``Σ`` the filter's posterior covariance), with the
third derivatives from central differences of the Jacobian along the columns of ``Σ^½`` (coordinates and
parameters): a Gaussian filter that matches the posterior's first moment instead of its mode (assumed density
filtering). ``t`` has two parts: ``Hᵀ tr(R_m Σ)``, the residuals' curvature (what a second-order EKF adds to the
predicted reading), and ``2 R_m Σ H_mᵀ``, the Jacobian's change across the posterior; ``--terms`` keeps one.
About 30 evaluations per frame: slow, for the measurement only.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from kinefuse.api import estimate
from kinefuse.estimation.options import EstimationOptions
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from common import option_value  # (bench/, the script's folder, is on sys.path)

MODEL = Path(__file__).with_name("models") / "hand_lever.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise", type=float, default=0.005, help="marker noise std (m)")
    ap.add_argument("--method", default="filter", choices=("filter", "smoother"))
    ap.add_argument("--wrist-centre-known", action="store_true", help="hand offset_std 0 (as Plug-in Gait)")
    ap.add_argument("--posterior-mean", action="store_true",
                    help="move each frame's estimate to its posterior mean (Laplace; see the docstring)")
    ap.add_argument("--terms", default="both", choices=("both", "curvature", "jacobian"))
    ap.add_argument("overrides", nargs="*", help="EstimationOptions overrides, key=value")
    a = ap.parse_args()
    if a.posterior_mean:
        _posterior_mean_filter(a.terms)
    text = MODEL.read_text().replace("noise = 0.005", f"noise = {a.noise!r}")
    if a.wrist_centre_known:
        text = text.replace("offset_std = 0.005", "offset_std = 0.0")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hand_lever.toml"
        path.write_text(text)
        model = load_model(path)
    opts = EstimationOptions(**{k: option_value(v) for k, v in (o.split("=", 1) for o in a.overrides)})
    sim = simulate(model, SimOptions(duration=a.duration, rate=60.0, seed=a.seed, miscalibrate=False))
    res = estimate(model, sim.recording, method=a.method, options=opts)
    late = sim.time >= sim.time[-1] / 2
    idx = np.linspace(0, len(sim.time) - 1, 6).astype(int)
    print("error / reported std at t =", ", ".join(f"{sim.time[i]:.1f}" for i in idx), "s (mm or mrad)")
    for name in ("FIN.position.x", "hand.offset.z", "FIN.position.y", "hand.ry", "hand.rz"):
        if name not in res.names:
            continue
        e = res.value(name) - sim.truth[:, sim.truth_columns.index(name)]
        s = res.std(name)
        cells = " ".join(f"{1000 * e[i]:7.1f}/{1000 * s[i]:5.1f}" for i in idx)
        print(f"  {name:16s} {cells}   error/std {np.sqrt(np.mean((e / s)[late] ** 2)):.2f}")


def _posterior_mean_filter(terms: str, eps: float = 0.05) -> None:
    """Make the filter move each frame's MAP to the frame's posterior mean (``--posterior-mean``): wraps the
    ``map_update`` that :mod:`kinefuse.estimation.filter` calls, for this process only."""
    import dataclasses

    import kinefuse.estimation.filter as kf_filter

    update = kf_filter.map_update
    w1, w2 = {"both": (1.0, 1.0), "curvature": (1.0, 0.0), "jacobian": (0.0, 1.0)}[terms]

    def posterior_mean(X, P, measure, *args, **kw):
        res = update(X, P, measure, *args, **kw)
        frame = getattr(measure, "__self__", None)
        if frame is None or not frame.use_params or res.r.size == 0:
            return res
        L = frame.layout
        sel = np.concatenate([np.arange(L.n), np.arange(L.size)[L.beta]])  # what the readings depend on
        ev, V = np.linalg.eigh(res.P[np.ix_(sel, sel)])
        S = np.zeros((L.size, len(ev)))
        S[sel] = V * np.sqrt(np.clip(ev, 0.0, None))  # Σ restricted there = S Sᵀ
        _, H = measure(res.X)
        HS = H @ S
        t = np.zeros(L.size)
        for a_ in range(S.shape[1]):  # G_a = ∂H/∂s_a; t = Σ_a Hᵀ G_a s_a + 2 G_aᵀ H s_a
            G = (measure(res.X + eps * S[:, a_])[1] - measure(res.X - eps * S[:, a_])[1]) / (2 * eps)
            t += w1 * (H.T @ (G @ S[:, a_])) + w2 * 2.0 * (G.T @ HS[:, a_])
        return dataclasses.replace(res, X=res.X - 0.5 * res.P @ t)

    kf_filter.map_update = posterior_mean


if __name__ == "__main__":
    main()
