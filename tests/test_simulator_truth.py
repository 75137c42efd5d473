"""`kinefuse simulate` checked independently: every reading recomputed from truth.csv + model_true.toml.

The simulator is run as a user runs it (``python -m kinefuse simulate ...``). Everything the check needs is
rebuilt here from FORMATS.md alone, with ``tomllib`` and ``scipy.spatial.transform.Rotation``; nothing of
kinefuse is imported (no kinematics, rotations, sensors, spec loader or CSV reader):

- kinematics: ``R_k = R_l · exp(frame_k) · J_k(θ_k)``, ``p_k = p_l + R_l · offset_k`` (free joints:
  ``+ R_l · [tx, ty, tz]``), joints free / ball / euler (intrinsic, so UPPERCASE letters for scipy) / axis2
  (``exp([0, ry, rz])``) / hinge (``angle`` about the unit ``axis``, default y) / fixed;
- readings as in the FORMATS sensor table. Angular velocity and the second time derivative of a sensor's
  position are NOT taken from any analytic formula: they are 5-point central finite differences of this
  file's own forward kinematics along ``q(t) + q'(t) h + q''(t) h²/2`` (truth's q, q', q''), whose first and
  second derivatives at ``h = 0`` are exactly those of the true trajectory. Sensor parameters are held at
  their value at ``t`` (sliding / soft-tissue artefact are slow; their own rate is not in the reading model);
- sensor parameters: the truth.csv column where there is one (time-varying), else model_true.toml's value
  (else the FORMATS default).

For every sensor and residual component, ``reading − recomputed`` must look like the configured noise:
``|mean| < 5σ/√N`` and ``|std/σ − 1| < 5/√(2N) + 0.01`` (5-sigma bounds of the sample mean and std of N
Gaussian samples). Orientation residuals are the rotation vector of ``conj(q_pred) ⊗ q_meas`` (sign-free).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

# the built-in model files, found without importing kinefuse (find_spec of a top-level package imports nothing)
BUILTIN_DIR = Path(importlib.util.find_spec("kinefuse").origin).parent / "model" / "builtin"

H_FD = 1e-3  # s, finite-difference step of the stencil (±h, ±2h)
STD_SLACK = 0.01

DEFAULT_COORDS = {
    "free": ["tx", "ty", "tz", "rx", "ry", "rz"],
    "ball": ["rx", "ry", "rz"],
    "axis2": ["ry", "rz"],
    "hinge": ["angle"],
    "fixed": [],
}
COMPONENTS = {
    "marker": ["x", "y", "z"],
    "pose": ["x", "y", "z", "qw", "qx", "qy", "qz"],
    "gyro": ["x", "y", "z"],
    "accel": ["x", "y", "z"],
    "magnetometer": ["x", "y", "z"],
    "orientation": ["qw", "qx", "qy", "qz"],
    "goniometer": ["angle"],
}
#: calibration parameters of each sensor type: (spec key, number of values, default)
PARAMS = {
    "marker": [("position", 3, None)],
    "pose": [("position", 3, None), ("rotation", 3, 0.0)],
    "gyro": [("rotation", 3, 0.0), ("bias", 3, 0.0)],
    "accel": [("position", 3, 0.0), ("rotation", 3, 0.0), ("bias", 3, 0.0)],
    "magnetometer": [("rotation", 3, 0.0)],
    "orientation": [("rotation", 3, 0.0), ("heading", 1, 0.0)],
    "goniometer": [("gain", 1, 1.0), ("bias", 1, 0.0)],
}


# --------------------------------------------------------------------------------------------- running

def simulate(model, out: Path, duration=10.0, rate=100.0, seed=1, *extra) -> Path:
    subprocess.run(
        [sys.executable, "-m", "kinefuse", "simulate", str(model), "--duration", str(duration), "--rate",
         str(rate), "--seed", str(seed), "--out", str(out), *map(str, extra)],
        check=True, capture_output=True, text=True,
    )
    return out


def read_table(path: Path) -> tuple[list[str], np.ndarray]:
    """A ``time,<columns>`` CSV; an empty cell or ``nan`` is NaN."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header = [h.strip() for h in rows[0]]
    cells = [[(float(c) if c.strip() not in ("", "nan") else math.nan) for c in row] for row in rows[1:] if row]
    return header, np.array(cells, dtype=float).reshape(len(cells), len(header))


def load_toml(path: Path) -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


def vec(value, n: int, default) -> np.ndarray:
    if value is None:
        value = default
    if isinstance(value, (int, float)):
        return np.full(n, float(value))
    arr = np.asarray(value, dtype=float)
    assert arr.shape == (n,), f"expected {n} values, got {value!r}"
    return arr


# --------------------------------------------------------------------------------------------- the model

@dataclass
class Seg:
    name: str
    parent: int
    joint: str
    coords: list[str]
    offset: np.ndarray
    offset_std: np.ndarray
    frame: np.ndarray
    sequence: str
    axis: np.ndarray


class Spec:
    """A model TOML read with FORMATS' rules only."""

    def __init__(self, raw: dict):
        self.raw = raw
        model = raw.get("model", {})
        self.gravity = vec(model.get("gravity"), 3, [0.0, 0.0, -9.81])
        g = np.linalg.norm(self.gravity)
        self.up = -self.gravity / g if g > 0 else np.array([0.0, 0.0, 1.0])
        self.magnetic_field = vec(model["magnetic_field"], 3, None) if "magnetic_field" in model else None
        self.segments: list[Seg] = []
        index: dict[str, int] = {}
        for t in raw["segments"]:
            joint = t["joint"]
            seq = t.get("sequence", "")
            coords = list(t.get("coords", list(seq) if joint == "euler" else DEFAULT_COORDS[joint]))
            axis = vec(t.get("axis"), 3, [0.0, 1.0, 0.0])
            parent = t.get("parent", "world")
            self.segments.append(Seg(
                t["name"], -1 if parent == "world" else index[parent], joint, coords,
                vec(t.get("offset"), 3, 0.0), vec(t.get("offset_std"), 3, 0.0), vec(t.get("frame"), 3, 0.0),
                seq, axis / np.linalg.norm(axis),
            ))
            index[t["name"]] = len(self.segments) - 1
        self.index = index
        self.sensors: list[dict] = list(raw.get("sensors", []))
        self.coord_names = [f"{s.name}.{c}" for s in self.segments for c in s.coords]

    def coord_slice(self, k: int) -> slice:
        start = sum(len(s.coords) for s in self.segments[:k])
        return slice(start, start + len(self.segments[k].coords))


def joint_rotation(seg: Seg, th: np.ndarray) -> tuple[Rotation, np.ndarray]:
    """``J(θ)`` for ``th (N, ncoords)`` and the free joint's translation ``(N, 3)`` (zero otherwise)."""
    N = th.shape[0]
    trans = np.zeros((N, 3))
    if seg.joint == "free":
        return Rotation.from_rotvec(th[:, 3:6]), th[:, 0:3]
    if seg.joint == "ball":
        return Rotation.from_rotvec(th), trans
    if seg.joint == "euler":
        return Rotation.from_euler(seg.sequence.upper(), th), trans  # uppercase: intrinsic
    if seg.joint == "axis2":
        return Rotation.from_rotvec(np.column_stack([np.zeros(N), th[:, 0], th[:, 1]])), trans
    if seg.joint == "hinge":
        return Rotation.from_rotvec(th[:, 0:1] * seg.axis), trans
    if seg.joint == "fixed":
        return Rotation.identity(N), trans
    raise AssertionError(f"unknown joint {seg.joint}")


def forward(spec: Spec, q: np.ndarray, offsets: np.ndarray) -> tuple[list[Rotation], list[np.ndarray]]:
    """World orientations and origins of every segment; ``q (N, n)``, ``offsets (S, 3)`` or ``(N, S, 3)``."""
    N = q.shape[0]
    offsets = np.broadcast_to(offsets, (N, len(spec.segments), 3))
    Rs: list[Rotation] = []
    ps: list[np.ndarray] = []
    for k, seg in enumerate(spec.segments):
        if seg.parent < 0:
            Rl, pl = Rotation.identity(N), np.zeros((N, 3))
        else:
            Rl, pl = Rs[seg.parent], ps[seg.parent]
        J, trans = joint_rotation(seg, q[:, spec.coord_slice(k)])
        Rs.append(Rl * Rotation.from_rotvec(seg.frame) * J)
        ps.append(pl + Rl.apply(offsets[:, k] + trans))
    return Rs, ps


# --------------------------------------------------------------------------------------------- a simulation

@dataclass
class Sim:
    out: Path
    prior: Spec
    true: Spec
    time: np.ndarray
    rec_cols: list[str]
    rec: np.ndarray
    truth: dict[str, np.ndarray]
    events: dict

    def column(self, name: str) -> np.ndarray:
        return self.rec[:, self.rec_cols.index(name)]


def load_sim(out: Path, prior_path: Path) -> Sim:
    for name in ("recording.csv", "truth.csv", "model_true.toml"):
        assert (out / name).is_file(), f"kinefuse simulate did not write {name}"
    rh, rv = read_table(out / "recording.csv")
    th, tv = read_table(out / "truth.csv")
    assert rh[0] == "time" and th[0] == "time"
    np.testing.assert_array_equal(rv[:, 0], tv[:, 0])
    assert len(set(th)) == len(th), "duplicate truth columns"
    truth = {c: tv[:, i] for i, c in enumerate(th) if i}
    for c, v in truth.items():
        assert np.all(np.isfinite(v)), f"truth.csv column {c} has missing values"
    events = json.loads((out / "simulation.json").read_text()) if (out / "simulation.json").exists() else {}
    return Sim(out, Spec(load_toml(prior_path)), Spec(load_toml(out / "model_true.toml")), rv[:, 0], rh[1:],
               rv[:, 1:], truth, events)


def sensor_param(sim: Sim, table: dict, key: str, n: int, default) -> np.ndarray:
    """The sensor parameter over time, ``(T, n)``: truth.csv's column, else model_true.toml's value."""
    T = len(sim.time)
    base = vec(table.get(key), n, default)
    out = np.repeat(base[None], T, 0)
    for j in range(n):
        col = f"{table['name']}.{key}" + (f".{'xyz'[j]}" if n == 3 else "")
        if col in sim.truth:
            out[:, j] = sim.truth[col]
    return out


@dataclass
class Kin:
    R: list[Rotation]  # per segment, (T,) at h = 0
    p: list[np.ndarray]
    Rh: list[list[Rotation]]  # per stencil point, per segment
    ph: list[list[np.ndarray]]


STENCIL = (-2, -1, 0, 1, 2)


def true_kinematics(sim: Sim) -> Kin:
    spec = sim.true
    T = len(sim.time)
    names = spec.coord_names
    for c in names:
        for suffix in ("", ".vel", ".acc"):
            assert c + suffix in sim.truth, f"truth.csv lacks {c + suffix}"
    q = np.column_stack([sim.truth[c] for c in names]) if names else np.zeros((T, 0))
    qd = np.column_stack([sim.truth[c + ".vel"] for c in names]) if names else np.zeros((T, 0))
    qdd = np.column_stack([sim.truth[c + ".acc"] for c in names]) if names else np.zeros((T, 0))
    offsets = np.zeros((T, len(spec.segments), 3))
    for k, seg in enumerate(spec.segments):
        for j, c in enumerate("xyz"):
            col = f"{seg.name}.offset.{c}"
            offsets[:, k, j] = sim.truth[col] if col in sim.truth else seg.offset[j]
    Qs = np.concatenate([q + qd * (i * H_FD) + qdd * ((i * H_FD) ** 2 / 2) for i in STENCIL])
    R, p = forward(spec, Qs, np.concatenate([offsets] * len(STENCIL)))
    Rh = [[Rk[i * T:(i + 1) * T] for Rk in R] for i in range(len(STENCIL))]
    ph = [[pk[i * T:(i + 1) * T] for pk in p] for i in range(len(STENCIL))]
    c = STENCIL.index(0)
    return Kin(Rh[c], ph[c], Rh, ph)


def d1(f: dict[int, np.ndarray], h: float) -> np.ndarray:
    return (8 * (f[1] - f[-1]) - (f[2] - f[-2])) / (12 * h)


def d2(f: dict[int, np.ndarray], h: float) -> np.ndarray:
    return (-f[2] + 16 * f[1] - 30 * f[0] + 16 * f[-1] - f[-2]) / (12 * h * h)


def predictions(sim: Sim, kin: Kin) -> dict[str, tuple[str, np.ndarray]]:
    """sensor name -> (type, expected reading (T, components)), quaternions ``(w, x, y, z)``."""
    spec = sim.true
    out: dict[str, tuple[str, np.ndarray]] = {}
    for table in spec.sensors:
        kind, name = table["type"], table["name"]
        P = {key: sensor_param(sim, table, key, n, d) for key, n, d in PARAMS[kind]}
        if kind == "goniometer":
            theta = sim.truth[f"{table['joint']}.{table['coord']}"]
            out[name] = (kind, (P["gain"][:, 0] * theta + P["bias"][:, 0])[:, None])
            continue
        k = spec.index[table["segment"]]
        Rk, pk = kin.R[k], kin.p[k]
        Rsen = Rotation.from_rotvec(P["rotation"]) if "rotation" in P else None
        if kind == "marker":
            pred = pk + Rk.apply(P["position"])
        elif kind == "pose":
            pred = np.column_stack([pk + Rk.apply(P["position"]), (Rk * Rsen).as_quat(scalar_first=True)])
        elif kind == "gyro":
            # world angular velocity: d/dh log(R(t+h) R(t)^T) at h = 0
            phi = {i: (kin.Rh[j][k] * Rk.inv()).as_rotvec() for j, i in enumerate(STENCIL)}
            omega = d1(phi, H_FD)
            pred = (Rk * Rsen).inv().apply(omega) + P["bias"]
        elif kind == "accel":
            x = {i: kin.ph[j][k] + kin.Rh[j][k].apply(P["position"]) for j, i in enumerate(STENCIL)}
            a = d2(x, H_FD)
            pred = (Rk * Rsen).inv().apply(a - spec.gravity) + P["bias"]
        elif kind == "magnetometer":
            pred = (Rk * Rsen).inv().apply(spec.magnetic_field)
        elif kind == "orientation":
            Rv = Rotation.from_rotvec(P["heading"][:, 0:1] * spec.up)
            pred = (Rv * Rk * Rsen).as_quat(scalar_first=True)
        else:
            raise AssertionError(f"unknown sensor type {kind}")
        out[name] = (kind, pred)
    return out


def residual(kind: str, z: np.ndarray, pred: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Residual components (names, ``(N, m)``) of readings ``z`` against ``pred`` (rows all finite)."""
    def rot_res(zq, pq):
        return (Rotation.from_quat(pq, scalar_first=True).inv() * Rotation.from_quat(zq, scalar_first=True)).as_rotvec()

    if kind == "pose":
        return ["x", "y", "z", "rot.x", "rot.y", "rot.z"], np.column_stack([z[:, :3] - pred[:, :3],
                                                                           rot_res(z[:, 3:], pred[:, 3:])])
    if kind == "orientation":
        return ["rot.x", "rot.y", "rot.z"], rot_res(z, pred)
    return COMPONENTS[kind], z - pred


def noise_stds(table: dict) -> np.ndarray:
    kind, noise = table["type"], table["noise"]
    if kind == "pose":
        return np.array([noise["position"]] * 3 + [noise["rotation"]] * 3, dtype=float)
    m = 1 if kind == "goniometer" else 3
    return vec(noise, m, None)


def noise_failures(label: str, names: list[str], r: np.ndarray, sigma: np.ndarray) -> list[str]:
    """Messages for every component whose residuals do not look like N(0, sigma²)."""
    bad = []
    N = r.shape[0]
    if N < 5:
        return [f"{label}: only {N} readings to check"]
    for j, c in enumerate(names):
        mean, std = float(np.mean(r[:, j])), float(np.std(r[:, j]))
        mean_tol = 5 * sigma[j] / math.sqrt(N)
        std_tol = 5 / math.sqrt(2 * N) + STD_SLACK
        if not (abs(mean) < mean_tol and abs(std / sigma[j] - 1) < std_tol):
            bad.append(f"{label}.{c}: residual mean {mean:.3g} (tol {mean_tol:.2g}), std {std:.3g} vs noise "
                       f"{sigma[j]:.3g} (ratio {std / sigma[j]:.3f}, tol 1±{std_tol:.3f}), max |r| "
                       f"{np.max(np.abs(r[:, j])):.3g}, N={N}")
    return bad


def sensor_readings(sim: Sim, table: dict) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's reading columns ``(T, components)`` and the mask of frames where it is present; asserts
    that readings are missing as a whole (all components together)."""
    cols = [f"{table['name']}.{c}" for c in COMPONENTS[table["type"]]]
    for c in cols:
        assert c in sim.rec_cols, f"recording.csv lacks column {c}"
    z = np.column_stack([sim.column(c) for c in cols])
    fin = np.isfinite(z)
    partial = np.flatnonzero(fin.any(1) & ~fin.all(1))
    assert partial.size == 0, f"{table['name']}: partly missing readings at frames {partial[:10]}"
    return z, fin.all(1)


def check_readings(sim: Sim, expected_missing: dict[str, np.ndarray] | None = None,
                   exclude: dict[str, np.ndarray] | None = None) -> dict[str, tuple[str, np.ndarray]]:
    """Every sensor's present readings minus the recomputation are the configured noise.

    ``expected_missing``: sensor -> mask of frames where its readings must be missing (default: none; pass
    ``None`` for a sensor to skip the missing check). ``exclude``: sensor -> mask of frames left out of the
    noise check (e.g. a label swap). Returns the predictions."""
    spec = sim.true
    kin = true_kinematics(sim)
    preds = predictions(sim, kin)
    expected = {c for t in spec.sensors for c in (f"{t['name']}.{x}" for x in COMPONENTS[t["type"]])}
    assert set(sim.rec_cols) == expected, (
        f"recording columns: extra {sorted(set(sim.rec_cols) - expected)}, missing {sorted(expected - set(sim.rec_cols))}")
    failures = []
    for table in spec.sensors:
        name, kind = table["name"], table["type"]
        z, present = sensor_readings(sim, table)
        if expected_missing is None or name not in expected_missing:
            want = np.zeros(len(sim.time), bool)
        else:
            want = expected_missing[name]
        if want is not None:
            np.testing.assert_array_equal(~present, want, err_msg=f"{name}: missing readings")
        use = present.copy()
        if exclude and name in exclude:
            use &= ~exclude[name]
        zs, ps = z[use], preds[name][1][use]
        if kind in ("pose", "orientation"):
            nq = np.linalg.norm(zs[:, -4:], axis=1)
            assert np.max(np.abs(nq - 1)) < 1e-9, f"{name}: quaternion readings not unit norm"
        comps, r = residual(kind, zs, ps)
        failures += noise_failures(name, comps, r, noise_stds(table))
    assert not failures, "readings differ from truth by more than the noise:\n" + "\n".join(failures)
    return preds


# --------------------------------------------------------------------------------------------- calibration

def check_calibration(sim: Sim, t0_consistent: bool = True) -> None:
    """model_true.toml: the prior model with every estimated prior mean replaced by a plausible draw
    (within 5 prior stds, jointly chi²-plausible); identical where the std is 0. truth.csv lists exactly the
    estimated offsets (constant, equal to model_true's), and every estimated sensor parameter; at t = 0 the
    sensor parameters equal model_true's (``t0_consistent``)."""
    check_truth_columns(sim)
    prior, true = sim.prior.raw, sim.true.raw
    z: list[float] = []
    problems: list[str] = []

    def compare(label, pv, tv, std, n, default):
        p, t, s = vec(pv, n, default), vec(tv, n, default), vec(std, n, 0.0)
        for j in range(n):
            where = f"{label}[{j}]" if n > 1 else label
            if s[j] == 0:
                if t[j] != p[j]:
                    problems.append(f"{where}: std 0 but true {t[j]!r} != prior {p[j]!r}")
            else:
                d = (t[j] - p[j]) / s[j]
                z.append(d)
                if t[j] == p[j] or abs(d) > 5:
                    problems.append(f"{where}: true {t[j]!r} vs prior {p[j]!r}, std {s[j]} ({d:+.2f} std)")

    pm, tm = dict(prior.get("model", {})), dict(true.get("model", {}))
    if "name" not in pm:
        tm.pop("name", None)
    assert pm == tm, f"[model] differs: prior {pm}, true {tm}"
    assert [s["name"] for s in prior["segments"]] == [s["name"] for s in true["segments"]]
    for ps, ts in zip(prior["segments"], true["segments"]):
        rest_p = {k: v for k, v in ps.items() if k != "offset"}
        rest_t = {k: v for k, v in ts.items() if k != "offset"}
        assert rest_p == rest_t, f"segment {ps['name']}: fields other than offset differ"
        compare(f"{ps['name']}.offset", ps.get("offset"), ts.get("offset"), ps.get("offset_std"), 3, 0.0)
        std = vec(ps.get("offset_std"), 3, 0.0)
        off = vec(ts.get("offset"), 3, 0.0)
        for j, c in enumerate("xyz"):
            col = f"{ps['name']}.offset.{c}"
            if std[j] > 0:
                assert col in sim.truth, f"truth.csv lacks {col}"
                np.testing.assert_array_equal(sim.truth[col], off[j], err_msg=col)
            else:
                assert col not in sim.truth, f"truth.csv has {col}, whose std is 0"
    assert [s["name"] for s in prior.get("sensors", [])] == [s["name"] for s in true.get("sensors", [])]
    for ps, ts in zip(prior.get("sensors", []), true.get("sensors", [])):
        keys = [k for k, _, _ in PARAMS[ps["type"]]]
        rest_p = {k: v for k, v in ps.items() if k not in keys}
        rest_t = {k: v for k, v in ts.items() if k not in keys}
        assert rest_p == rest_t, f"sensor {ps['name']}: fields other than its parameters differ"
        for key, n, default in PARAMS[ps["type"]]:
            compare(f"{ps['name']}.{key}", ps.get(key), ts.get(key), ps.get(f"{key}_std"), n, default)
            std = vec(ps.get(f"{key}_std"), n, 0.0)
            tv = vec(ts.get(key), n, default)
            for j in range(n):
                col = f"{ps['name']}.{key}" + (f".{'xyz'[j]}" if n == 3 else "")
                if std[j] > 0:
                    assert col in sim.truth, f"truth.csv lacks {col}"
                if t0_consistent and col in sim.truth:
                    assert sim.truth[col][0] == tv[j], f"{col}: truth at t=0 {sim.truth[col][0]!r} != model_true {tv[j]!r}"
    assert not problems, "model_true.toml vs the prior:\n" + "\n".join(problems)
    if z:
        ss, n = float(np.sum(np.square(z))), len(z)
        lo, hi = chi2.ppf(1e-6, n), chi2.isf(1e-6, n)
        assert lo < ss < hi, f"true calibration vs prior: sum of squared z = {ss:.1f} for {n} draws, outside [{lo:.1f}, {hi:.1f}]"


def check_truth_columns(sim: Sim) -> None:
    """Every truth.csv column is named as in states.csv (FORMATS "Results"), without ``.std``."""
    allowed = {c + s for c in sim.true.coord_names for s in ("", ".vel", ".acc")}
    allowed |= {f"{seg.name}.offset.{c}" for seg in sim.true.segments for c in "xyz"}
    for t in sim.true.sensors:
        for key, n, _ in PARAMS[t["type"]]:
            allowed |= {f"{t['name']}.{key}.{c}" for c in "xyz"} if n == 3 else {f"{t['name']}.{key}"}
    unknown = sorted(set(sim.truth) - allowed)
    assert not unknown, f"truth.csv columns not named as in states.csv: {unknown}"


def check_truth_derivatives(sim: Sim) -> None:
    """truth's .vel and .acc are the time derivatives of the coordinates (5-point differences of the samples)."""
    dt = float(np.median(np.diff(sim.time)))
    for c in sim.true.coord_names:
        q, qd, qdd = sim.truth[c], sim.truth[c + ".vel"], sim.truth[c + ".acc"]
        f = {i: q[2 + i: len(q) - 2 + i] for i in (-2, -1, 0, 1, 2)}
        np.testing.assert_allclose(d1(f, dt), qd[2:-2], atol=1e-4, err_msg=f"{c}.vel")
        np.testing.assert_allclose(d2(f, dt), qdd[2:-2], atol=2e-3, err_msg=f"{c}.acc")


# --------------------------------------------------------------------------------------------- a user's model

USER_TOML = """
[model]
name = "usermodel"
magnetic_field = [0.2, 0.05, -0.4]
{gravity}

[[segments]]
name = "pelvis"
parent = "world"
joint = "free"
offset = [0.1, -0.2, 0.95]
offset_std = [0.01, 0.0, 0.02]
frame = [0.05, -0.03, 0.1]

[[segments]]
name = "torso"
parent = "pelvis"
joint = "ball"
offset = [-0.05, 0.0, 0.12]
offset_std = 0.02
frame = [0.1, 0.2, -0.1]
initial = [0.1, -0.1, 0.2]

[[segments]]
name = "head"
parent = "torso"
joint = "fixed"
offset = [0.0, 0.0, 0.45]
frame = [0.0, 0.0, 0.3]

[[segments]]
name = "thigh"
parent = "pelvis"
joint = "euler"
sequence = "zxy"
offset = [0.0, -0.09, -0.03]
offset_std = 0.015
frame = [0.0, 0.0, 0.3]
initial = [0.2, -0.1, -0.4]

[[segments]]
name = "shank"
parent = "thigh"
joint = "hinge"
axis = [1.0, 0.5, 0.0]
coords = ["knee"]
offset = [0.0, 0.01, -0.42]
offset_std = 0.02
frame = [-0.1, 0.05, 0.2]
initial = 0.6

[[segments]]
name = "foot"
parent = "shank"
joint = "axis2"
offset = [0.02, 0.0, -0.41]
offset_std = [0.01, 0.01, 0.0]
frame = [0.0, 1.5707963267948966, 0.0]

[[segments]]
name = "upperarm"
parent = "torso"
joint = "euler"
sequence = "yx"
coords = ["flex", "abd"]
offset = [0.03, -0.18, 0.33]
offset_std = 0.02
frame = [0.2, 0.0, -0.15]
initial = [-0.5, -0.2]

[[sensors]]
name = "m_pelvis"
type = "marker"
segment = "pelvis"
position = [0.12, 0.05, 0.02]
noise = 0.002

[[sensors]]
name = "m_shank"
type = "marker"
segment = "shank"
position = [0.03, -0.05, -0.2]
position_std = 0.02
noise = [0.002, 0.003, 0.004]

[[sensors]]
name = "m_foot"
type = "marker"
segment = "foot"
position = [0.15, 0.0, 0.05]
position_std = [0.01, 0.0, 0.02]
noise = 0.003

[[sensors]]
name = "torso_pose"
type = "pose"
segment = "torso"
position = [0.1, 0.0, 0.2]
position_std = 0.02
rotation = [0.1, -0.2, 0.05]
rotation_std = 0.05
noise = {{ position = 0.003, rotation = 0.02 }}

[[sensors]]
name = "shank_gyro"
type = "gyro"
segment = "shank"
position = [0.04, 0.0, -0.1]
rotation = [0.3, -0.1, 0.2]
rotation_std = 0.05
bias = [0.01, -0.02, 0.03]
bias_std = 0.01
noise = 0.02

[[sensors]]
name = "arm_gyro"
type = "gyro"
segment = "upperarm"
rotation = [-0.4, 0.2, 1.0]
rotation_std = [0.05, 0.0, 0.05]
bias = [0.0, 0.05, -0.02]
bias_std = [0.02, 0.0, 0.0]
noise = [0.01, 0.015, 0.02]

[[sensors]]
name = "foot_acc"
type = "accel"
segment = "foot"
position = [0.05, 0.01, -0.03]
position_std = 0.01
rotation = [-0.2, 0.1, 0.4]
rotation_std = 0.05
bias = [0.1, -0.05, 0.2]
bias_std = [0.05, 0.05, 0.1]
noise = 0.05

[[sensors]]
name = "arm_acc"
type = "accel"
segment = "upperarm"
position = [0.02, -0.04, -0.15]
position_std = [0.02, 0.0, 0.03]
rotation = [0.5, 0.0, -0.3]
rotation_std = 0.04
bias = [0.0, 0.1, 0.0]
bias_std = 0.05
noise = 0.03

[[sensors]]
name = "head_mag"
type = "magnetometer"
segment = "head"
rotation = [0.1, 0.2, 0.3]
rotation_std = 0.05
noise = 0.01

[[sensors]]
name = "thigh_ori"
type = "orientation"
segment = "thigh"
rotation = [0.1, 0.0, -0.2]
rotation_std = 0.05
heading = 0.5
heading_std = 0.3
noise = 0.01

[[sensors]]
name = "foot_ori"
type = "orientation"
segment = "foot"
rotation = [0.0, 0.3, 0.0]
heading = -1.2
heading_std = 0.2
noise = [0.01, 0.02, 0.015]

[[sensors]]
name = "knee_gonio"
type = "goniometer"
joint = "shank"
coord = "knee"
gain = 1.05
gain_std = 0.05
bias = 0.02
bias_std = 0.03
noise = 0.005

[[sensors]]
name = "hip_gonio"
type = "goniometer"
joint = "thigh"
coord = "x"
bias = -0.1
bias_std = 0.02
noise = 0.01
"""

GRAVITY = {"z_up_default": "", "y_up": "gravity = [0.0, -9.81, 0.0]"}


# --------------------------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("simtruth")


@pytest.fixture(scope="module")
def user_models(tmp) -> dict[str, Path]:
    paths = {}
    for key, g in GRAVITY.items():
        p = tmp / f"user_{key}.toml"
        p.write_text(USER_TOML.format(gravity=g))
        paths[key] = p
    return paths


@pytest.fixture(scope="module")
def arm7(tmp) -> Path:
    return simulate("arm7", tmp / "arm7", 10, 100, 1)


def builtin(name: str) -> Path:
    return BUILTIN_DIR / f"{name}.toml"


# --------------------------------------------------------------------------------------------- tests

def test_arm7_readings_are_truth_plus_noise(arm7):
    sim = load_sim(arm7, builtin("arm7"))
    assert len(sim.time) == 1000
    np.testing.assert_allclose(sim.time, np.arange(1000) / 100.0, atol=1e-12)
    check_readings(sim)
    check_calibration(sim)
    check_truth_derivatives(sim)


@pytest.mark.parametrize("option,value", [("--slide", 0.03), ("--sta", 0.01)])
def test_arm7_time_varying_placement(tmp, option, value):
    out = simulate("arm7", tmp / f"arm7{option}", 10, 100, 1, option, value)
    sim = load_sim(out, builtin("arm7"))
    moved = 0
    # by default the sensors whose position is estimated slide (and all of them take soft-tissue artefact);
    # arm7's trunk sensor defines the trunk frame (position_std 0)
    estimated = [t for t in sim.true.sensors if np.any(np.asarray(t.get("position_std", 0.0)) > 0)]
    assert len(estimated) == 3
    for t in sim.true.sensors:
        if f"{t['name']}.position.x" not in sim.truth:
            assert t not in estimated and option == "--slide", t["name"]
            continue
        pos = np.column_stack([sim.truth[f"{t['name']}.position.{c}"] for c in "xyz"])
        if np.ptp(pos, axis=0).max() > 0:
            moved += 1
        if option == "--slide":  # slides `value` metres over the trial
            assert abs(np.linalg.norm(pos[-1] - pos[0]) - value) < 1e-6 * value, t["name"]
    expected = len(estimated) if option == "--slide" else len(sim.true.sensors)
    assert moved == expected, "the sliding sensors' placements should vary over time"
    check_readings(sim)
    # with soft-tissue artefact the placement at t = 0 is displaced from the (mean) placement in model_true.toml
    check_calibration(sim, t0_consistent=option == "--slide")


def test_fullbody_markers(tmp):
    out = simulate("fullbody", tmp / "fullbody", 10, 100, 1)
    sim = load_sim(out, builtin("fullbody"))
    assert len(sim.true.sensors) == 39 and all(t["type"] == "marker" for t in sim.true.sensors)
    check_readings(sim)
    check_calibration(sim)
    check_truth_derivatives(sim)


@pytest.mark.parametrize("gravity", list(GRAVITY))
def test_user_model_every_sensor_type(tmp, user_models, gravity):
    out = simulate(user_models[gravity], tmp / f"user_{gravity}", 5, 100, 3)
    sim = load_sim(out, user_models[gravity])
    assert len(sim.time) == 500
    assert {t["type"] for t in sim.true.sensors} == set(COMPONENTS)
    check_readings(sim)
    check_calibration(sim)
    check_truth_derivatives(sim)


def test_deterministic(tmp, arm7):
    again = simulate("arm7", tmp / "arm7_again", 10, 100, 1)
    other = simulate("arm7", tmp / "arm7_seed2", 10, 100, 2)
    a = (arm7 / "recording.csv").read_bytes()
    assert (again / "recording.csv").read_bytes() == a
    assert (again / "truth.csv").read_bytes() == (arm7 / "truth.csv").read_bytes()
    assert (again / "model_true.toml").read_bytes() == (arm7 / "model_true.toml").read_bytes()
    assert (other / "recording.csv").read_bytes() != a
    assert (other / "truth.csv").read_bytes() != (arm7 / "truth.csv").read_bytes()


def test_dropout(tmp, user_models):
    model = user_models["z_up_default"]
    out = simulate(model, tmp / "user_dropout", 10, 100, 3, "--dropout", 0.1)
    sim = load_sim(out, model)
    T = len(sim.time)
    tol = 5 * math.sqrt(0.1 * 0.9 / T)
    for t in sim.true.sensors:
        _, present = sensor_readings(sim, t)  # whole readings only
        frac = 1 - present.mean()
        assert abs(frac - 0.1) < tol, f"{t['name']}: {frac:.3f} of readings missing, expected 0.1 ± {tol:.3f}"
    check_readings(sim, expected_missing={t["name"]: None for t in sim.true.sensors})


def test_gaps(tmp, user_models):
    model = user_models["z_up_default"]
    out = simulate(model, tmp / "user_gaps", 10, 100, 3, "--gaps", 2, "--gap-duration", 0.5)
    sim = load_sim(out, model)
    gaps = sim.events["gaps"]
    assert len(gaps) == 2
    names = [t["name"] for t in sim.true.sensors]
    missing = {n: np.zeros(len(sim.time), bool) for n in names}
    for g in gaps:
        assert g["sensor"] in names
        assert abs((g["end"] - g["start"]) - 0.5) <= 0.01 + 1e-9, g  # 0.5 s: 50 frames, start..end inclusive
        missing[g["sensor"]] |= (sim.time >= g["start"] - 1e-9) & (sim.time <= g["end"] + 1e-9)
    # contiguous stretches of whole readings, missing exactly where simulation.json says, nowhere else
    check_readings(sim, expected_missing=missing)


def test_marker_swap(tmp):
    out = simulate("fullbody", tmp / "fullbody_swap", 10, 100, 1, "--swaps", 1)
    sim = load_sim(out, builtin("fullbody"))
    swaps = sim.events["swaps"]
    assert len(swaps) == 1
    (m1, m2), start, end = swaps[0]["sensors"], swaps[0]["start"], swaps[0]["end"]
    assert m1 != m2
    inside = (sim.time >= start - 1e-9) & (sim.time <= end + 1e-9)
    assert inside.sum() == round(0.3 * 100)
    # outside the interval (and for every other marker everywhere): noise only
    preds = check_readings(sim, exclude={m1: inside, m2: inside})
    tables = {t["name"]: t for t in sim.true.sensors}
    failures = []
    for a, b in ((m1, m2), (m2, m1)):
        z, _ = sensor_readings(sim, tables[a])
        sigma = noise_stds(tables[b])
        failures += noise_failures(f"{a} (swapped, vs {b}'s prediction)", ["x", "y", "z"],
                                   z[inside] - preds[b][1][inside], sigma)
        own = np.linalg.norm(z[inside] - preds[a][1][inside], axis=1)
        assert np.min(own) > 10 * noise_stds(tables[a]).max(), f"{a}: readings in the swap interval are its own"
    assert not failures, "\n".join(failures)
