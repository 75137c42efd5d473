"""``kinefuse demo``: the paper's 7-DOF arm experiment (section V) end to end, on built-in simulated data.

The built-in arm7, 60 s at 100 Hz, simulated with sensor placements and segment sizes drawn from the priors
(about 3 cm off) and the forearm sensor sliding 3 cm; estimated by the filter; a table of joint-angle errors
in the first 10 s and after, calibration errors at the start and end, and error/std; figures like the
paper's Figs. 2 and 3.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .api import Result, estimate
from .io.results import write_summary
from .report.figures import joint_angles_figure, sensor_position_figure
from .sensors.registry import load_model
from .sim.simulate import SimOptions, Simulation, simulate, write_simulation

SLIDING = "forearm_pose"


@dataclass(frozen=True)
class DemoReport:
    rows: list[tuple[str, str, str, str]]  # (quantity, first 10 s / start, after / end, error/std)
    files: list[Path]
    result: Result
    simulation: Simulation
    numbers: dict


def _truth(sim: Simulation, name: str) -> np.ndarray:
    return sim.truth[:, sim.truth_columns.index(name)]


def run_demo(out: str | Path, seed: int = 1, duration: float = 60.0, rate: float = 100.0,
             progress=None) -> DemoReport:
    out = Path(out)
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=duration, rate=rate, seed=seed, slide=0.03,
                                     slide_sensors=(SLIDING,)))
    files = write_simulation(sim, out / "data")
    res = estimate(model, sim.recording, progress=progress)
    files += res.write(out / "estimate")
    t = sim.time
    early = t < min(10.0, t[-1] / 2)
    late = ~early
    half = t >= t[-1] / 2
    body = model.body
    joints = [c for c in body.coord_names if not c.startswith("trunk.")]
    rows, numbers = [], {"joint_rmse_deg": {}, "calibration_error": {}, "error_over_std": {}}
    for c in joints:
        e = res.value(c) - _truth(sim, c)
        z = e / res.std(c)
        r1, r2 = np.degrees(np.sqrt(np.mean(e[early] ** 2))), np.degrees(np.sqrt(np.mean(e[late] ** 2)))
        zr = float(np.sqrt(np.mean(z[half] ** 2)))
        rows.append((f"{c} (deg RMSE)", f"{r1:.2f}", f"{r2:.2f}", f"{zr:.2f}"))
        numbers["joint_rmse_deg"][c] = {"first": r1, "after": r2}
        numbers["error_over_std"][c] = zr
    groups = {"joint centres (mm)": [], "sensor positions (mm)": [], "sensor rotations (deg)": []}
    for name in res.output.layout.params.names:
        key = ("joint centres (mm)" if ".offset." in name else
               "sensor positions (mm)" if ".position." in name else "sensor rotations (deg)")
        groups[key].append(name)
    for key, names in groups.items():
        if not names:
            continue
        scale = np.degrees(1.0) if "deg" in key else 1000.0
        E = np.stack([res.value(nm) - _truth(sim, nm) for nm in names], 1)
        Z = E / np.stack([res.std(nm) for nm in names], 1)
        e0, e1 = scale * np.sqrt(np.mean(E[0] ** 2)), scale * np.sqrt(np.mean(E[-1] ** 2))
        zr = float(np.sqrt(np.mean(Z[half] ** 2)))
        rows.append((f"{key}, RMS of {len(names)}", f"{e0:.1f}", f"{e1:.1f}", f"{zr:.2f}"))
        for nm in names:
            numbers["calibration_error"][nm] = {"start": float(abs(res.value(nm)[0] - _truth(sim, nm)[0])),
                                                "end": float(abs(res.value(nm)[-1] - _truth(sim, nm)[-1]))}
            numbers["error_over_std"][nm] = float(np.sqrt(np.mean(((res.value(nm) - _truth(sim, nm))
                                                                   / res.std(nm))[half] ** 2)))
    est = np.stack([res.value(c) for c in joints], 1)
    sd = np.stack([res.std(c) for c in joints], 1)
    tru = np.stack([_truth(sim, c) for c in joints], 1)
    files.append(joint_angles_figure(out / "fig2_joint_angles.png", t, joints, tru, est, sd,
                                     "arm7: true (solid) and estimated (dashed) joint angles, ±2σ"))
    pn = [f"{SLIDING}.position.{c}" for c in "xyz"]
    files.append(sensor_position_figure(out / "fig3_sensor_position.png", t, SLIDING,
                                        np.stack([_truth(sim, n) for n in pn], 1),
                                        np.stack([res.value(n) for n in pn], 1),
                                        np.stack([res.std(n) for n in pn], 1)))
    numbers["frames_per_second"] = res.summary["frames_per_second"]
    write_summary(out / "demo.json", numbers)
    files.append(out / "demo.json")
    return DemoReport(rows, files, res, sim, numbers)
