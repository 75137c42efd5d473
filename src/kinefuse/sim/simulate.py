"""Synthetic recordings from a model, with the truth beside them (``kinefuse simulate``).

The truth: a smooth random trajectory within the coordinates' ranges (:mod:`.trajectory`); a true
calibration drawn from the priors (``offset + N(0, offset_std)``, ``param + N(0, std)``); optionally sensor
sliding (each sensor's placement drifts smoothly by ``slide`` metres over the trial, in a random direction)
and soft-tissue artefact (a displacement of ``sta`` metres per radian of the segment's own joint motion, in
random directions). Readings: every sensor's expected reading at the true, time-varying calibration, plus
noise with the sensor's configured std (orientation noise as ``q ⊗ exp(e)``, quaternion signs random);
then dropouts (single missing readings), gaps (longer stretches) and marker label swaps, each listed in
``simulation.json``. Deterministic for a given seed.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from ..io.recording import Recording, write_csv
from ..model.kinematics import forward
from ..model.spec import SpecError
from ..sensors.registry import Model, build_model
from ..model.spec import parse_spec
from .trajectory import random_trajectory, smooth_trajectory


@dataclass(frozen=True)
class SimOptions:
    """What to simulate. Every perturbation is off (0) by default except the miscalibration."""

    duration: float = 10.0
    """trial length (s)"""
    rate: float = 100.0
    """frames per second"""
    seed: int = 0
    miscalibrate: bool = True
    """draw the true offsets and sensor parameters from their priors (else: the prior means)"""
    slide: float = 0.0
    """m: each sliding sensor's placement moves this far over the trial, ``(1 - cos(π t / T)) / 2`` in time,
    in a random direction"""
    slide_sensors: tuple[str, ...] | None = None
    """which sensors slide (default: every sensor whose position is estimated, i.e. has a nonzero
    position_std; a sensor whose placement is known exactly would take its segment with it)"""
    sta: float = 0.0
    """m/rad: soft-tissue artefact, displacement per radian of the segment's own rotational coordinates"""
    dropout: float = 0.0
    """probability that a sensor's reading is missing in a frame"""
    gaps: int = 0
    """number of longer gaps (one random sensor missing for ``gap_duration``)"""
    gap_duration: float = 0.5
    """s"""
    swaps: int = 0
    """number of marker label swaps (two markers' readings exchanged for ``swap_duration``)"""
    swap_duration: float = 0.3
    """s"""
    motion: str = "smooth"
    """``smooth``: sums of sinusoids inside each coordinate's range (:func:`.trajectory.smooth_trajectory`);
    ``random``: white jerk as the estimator's process model assumes, kept near the range's centre
    (:func:`.trajectory.random_trajectory`), for checking error bars on the estimator's own footing"""
    jerk_std: float = 100.0
    """``random`` motion: white-jerk intensity (rad/s³/√Hz, m/s³/√Hz); a segment's ``jerk_std`` overrides it,
    as in the estimator"""

    def __post_init__(self) -> None:
        checks = [
            ("duration", self.duration > 0), ("rate", self.rate > 0), ("slide", self.slide >= 0),
            ("sta", self.sta >= 0), ("dropout", 0 <= self.dropout < 1), ("gaps", self.gaps >= 0),
            ("gap_duration", self.gap_duration > 0), ("swaps", self.swaps >= 0),
            ("swap_duration", self.swap_duration > 0), ("jerk_std", self.jerk_std > 0),
        ]
        for name, ok in checks:
            value = getattr(self, name)
            if not ok or not np.isfinite(value):
                raise SpecError(f"simulation option {name}: invalid value {value!r}")
        if self.motion not in ("smooth", "random"):
            raise SpecError(f"simulation option motion: must be smooth or random, got {self.motion!r}")
        if round(self.duration * self.rate) < 2:
            raise SpecError("simulation options: duration * rate must give at least 2 frames")


@dataclass(frozen=True, eq=False)
class Simulation:
    model: Model  # the model the simulation was asked for (priors)
    true_model: Model  # the same with prior means replaced by the true calibration: placements at t = 0
    # before soft-tissue artefact (truth.csv has the time-varying placements, artefact included)
    time: np.ndarray  # (T,)
    q: np.ndarray  # (T, n)
    qd: np.ndarray
    qdd: np.ndarray
    offsets: np.ndarray  # (S, 3) true joint offsets
    params: dict[str, np.ndarray]  # sensor name -> (T, k) true parameters over time
    recording: Recording
    truth_columns: tuple[str, ...]
    truth: np.ndarray  # (T, len(truth_columns))
    events: dict = field(default_factory=dict)


def _true_raw(model: Model, offsets: np.ndarray, params0: dict[str, np.ndarray]) -> dict:
    """The model's spec with every estimated prior mean replaced by its true value."""
    raw = copy.deepcopy(model.raw)
    raw.setdefault("model", {})
    raw["model"]["name"] = model.body.name
    for k, seg in enumerate(model.body.segments):
        if np.any(seg.offset_std > 0):
            raw["segments"][k]["offset"] = [float(x) for x in offsets[k]]
    for i, s in enumerate(model.sensors):
        table = raw["sensors"][i]
        for j, pname in enumerate(s.param_names):
            if s.std[j] == 0:
                continue
            key, _, comp = pname.partition(".")
            if comp:
                vec = list(table.get(key, [0.0, 0.0, 0.0]))
                vec["xyz".index(comp)] = float(params0[s.name][j])
                table[key] = vec
            else:
                table[key] = float(params0[s.name][j])
    return raw


def simulate(model: Model, options: SimOptions = SimOptions()) -> Simulation:
    body = model.body
    rng = np.random.default_rng(options.seed)
    if options.motion == "random":
        jerk = np.full(body.ncoords, options.jerk_std)
        for k, seg in enumerate(body.segments):
            if seg.jerk_std is not None:
                jerk[body.coord_slice(k)] = seg.jerk_std
        t, q, qd, qdd = random_trajectory(body, options.duration, options.rate, rng, jerk)
    else:
        t, q, qd, qdd = smooth_trajectory(body, options.duration, options.rate, rng)
    T, duration = len(t), t[-1] if len(t) > 1 else options.duration

    # true calibration
    offsets = body.offsets.copy()
    if options.miscalibrate:
        offsets = offsets + rng.normal(size=offsets.shape) * body.offset_stds
    params: dict[str, np.ndarray] = {}
    params0: dict[str, np.ndarray] = {}
    names = {s.name for s in model.sensors}
    if options.slide_sensors is not None:
        unknown = [n for n in options.slide_sensors if n not in names]
        if unknown:
            raise SpecError(f"{model.source}: --slide-sensors: no sensor named {', '.join(unknown)}")
    for s in model.sensors:
        p0 = s.mean + (rng.normal(size=s.mean.shape) * s.std if options.miscalibrate else 0.0)
        params0[s.name] = p0
        p = np.repeat(p0[None], T, 0)
        if "position.x" in s.param_names:
            i = s.param_names.index("position.x")
            slides = (s.name in options.slide_sensors if options.slide_sensors is not None
                      else bool(np.any(s.std[i : i + 3] > 0)))
            if options.slide > 0 and slides:
                u = rng.normal(size=3)
                u *= options.slide / np.linalg.norm(u)
                p[:, i : i + 3] += u * ((1 - np.cos(np.pi * t / duration)) / 2)[:, None]
            rot_coords = [j for j in range(body.coord_slice(s.segment).start, body.coord_slice(s.segment).stop)
                          if not body.coord_translational[j]] if s.segment >= 0 else []
            if options.sta > 0 and rot_coords:
                motion = q[:, rot_coords] - q[:, rot_coords].mean(0)
                B = rng.normal(size=(3, motion.shape[1])) / np.sqrt(3 * motion.shape[1])
                p[:, i : i + 3] += options.sta * motion @ B.T
        params[s.name] = p

    # readings
    kin = forward(body, q, qd, qdd, offsets)
    columns: list[str] = []
    blocks: list[np.ndarray] = []
    for s in model.sensors:
        pred = s.predict(body, kin, params[s.name])
        z = s.add_noise(pred, rng.normal(size=(T, s.tangent_dim)) * s.noise)
        if s.components[-4:] == ("qw", "qx", "qy", "qz"):
            z[:, -4:] *= rng.choice([-1.0, 1.0], size=(T, 1))
        if options.dropout > 0:
            z[rng.random(T) < options.dropout] = np.nan
        columns += s.columns
        blocks.append(z)
    values = np.concatenate(blocks, 1) if blocks else np.zeros((T, 0))
    events: dict = {"options": asdict(options), "gaps": [], "swaps": []}
    col_of = {s.name: [columns.index(c) for c in s.columns] for s in model.sensors}

    def stretch(length_s: float) -> tuple[int, int]:
        n = max(1, min(T - 1, int(round(length_s * options.rate))))
        start = int(rng.integers(0, T - n + 1))
        return start, start + n

    if model.sensors:
        for _ in range(options.gaps):
            s = model.sensors[int(rng.integers(len(model.sensors)))]
            a, b = stretch(options.gap_duration)
            values[a:b, col_of[s.name]] = np.nan
            events["gaps"].append({"sensor": s.name, "start": float(t[a]), "end": float(t[b - 1])})
    markers = [s.name for s in model.sensors if s.kind == "marker"]
    if options.swaps and len(markers) < 2:
        raise SpecError(f"{model.source}: label swaps need at least two marker sensors")
    for _ in range(options.swaps):
        m1, m2 = rng.choice(markers, 2, replace=False)
        a, b = stretch(options.swap_duration)
        c1, c2 = col_of[str(m1)], col_of[str(m2)]
        values[a:b, c1], values[a:b, c2] = values[a:b, c2].copy(), values[a:b, c1].copy()
        events["swaps"].append({"sensors": [str(m1), str(m2)], "start": float(t[a]), "end": float(t[b - 1])})
    recording = Recording(t, tuple(columns), values, source="simulation")

    # truth, named as in states.csv
    tcols: list[str] = []
    tvals: list[np.ndarray] = []
    for i, name in enumerate(body.coord_names):
        tcols += [name, f"{name}.vel", f"{name}.acc"]
        tvals += [q[:, i], qd[:, i], qdd[:, i]]
    for k, seg in enumerate(body.segments):
        for j, c in enumerate("xyz"):
            if seg.offset_std[j] > 0:
                tcols.append(f"{seg.name}.offset.{c}")
                tvals.append(np.full(T, offsets[k, j]))
    for s in model.sensors:
        p = params[s.name]
        for j, pname in enumerate(s.param_names):
            if s.std[j] > 0 or np.ptp(p[:, j]) > 0:
                tcols.append(f"{s.name}.{pname}")
                tvals.append(p[:, j])
    truth = np.stack(tvals, 1) if tvals else np.zeros((T, 0))
    true_model = build_model(parse_spec(_true_raw(model, offsets, params0), source=model.source))
    return Simulation(model, true_model, t, q, qd, qdd, offsets, params, recording, tuple(tcols), truth, events)


def write_simulation(sim: Simulation, out: str | Path) -> list[Path]:
    """Write ``recording.csv``, ``truth.csv``, ``model_true.toml`` and ``simulation.json`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rec = sim.recording
    write_csv(out / "recording.csv", rec.time, rec.columns, rec.values)
    write_csv(out / "truth.csv", sim.time, sim.truth_columns, sim.truth)
    with open(out / "model_true.toml", "wb") as f:
        tomli_w.dump(sim.true_model.raw, f)
    with open(out / "simulation.json", "w") as f:
        json.dump(sim.events, f, indent=2)
    return [out / n for n in ("recording.csv", "truth.csv", "model_true.toml", "simulation.json")]
