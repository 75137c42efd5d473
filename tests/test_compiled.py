"""The compiled evaluation of frames of markers, pose sensors, fused IMU orientations, gyroscopes, accelerometers,
magnetometers and goniometers (kinefuse.estimation.compiled): the forward kinematics of the joint plan (with the
rates where a sensor reads them), the readings' residuals and their whitened Jacobian in state coordinates, in
compiled functions (numba).

Checked:
- on OpenSim's gait2354, Rajagopal and arm26 bodies, the built-in fullbody and arm7, and the custom body of
  tests/test_fast_custom_joint.py with every planned joint kind (free, ball, axis2, Euler, hinge, fixed; custom
  joints with constant turns before and between driven axes, constant shifts, spline, polynomial, multiplier,
  composite and piecewise-linear functions, a translation-only joint), with markers on every segment,
  goniometers, pose sensors, orientation sensors, gyroscopes, accelerometers and magnetometers (rows
  interleaved), the parameters estimated (joint offsets, placements, sensor rotations, headings, gains and
  biases) or not, at states with random rates: a frame's residuals, Jacobian and held combinations' Jacobian
  equal the array path's (``forward`` and ``stack``) to rounding;
- the Jacobian equals central differences of the residuals, the rates' columns included;
- a frame with a sensor type of the user's own, a body with a joint the plan does not take and a non-finite
  state take the array path, and so does every frame where numba can cache nothing;
- the filter's estimates are the same both ways (markers, pose sensors, fused orientations, accelerometers and
  gyroscopes).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kinefuse.estimation import compiled
from kinefuse.estimation.filter import _Frame, build_layout, initial_state
from kinefuse.estimation.options import EstimationOptions
from kinefuse.model.body import Body
from kinefuse.model.spec import load_spec, parse_spec
from kinefuse.sensors.accel import Accel
from kinefuse.sensors.goniometer import Goniometer
from kinefuse.sensors.gyro import Gyro
from kinefuse.sensors.magnetometer import Magnetometer
from kinefuse.sensors.marker import Marker
from kinefuse.sensors.orientation import Orientation
from kinefuse.sensors.pose import Pose

from test_fast_custom_joint import SPEC, _osim_body


def _body(name: str) -> Body:
    if name in ("gait2354", "rajagopal", "arm26"):
        return _osim_body(name)
    if name == "mixed":  # (its spec's axes are made unit vectors: every joint is planned)
        return parse_spec(SPEC).body
    return load_spec(name).body


def _sensors(body: Body, rng) -> tuple:
    """Two markers per segment (placements estimated, std 1 cm), a goniometer after every third marker (gain and
    bias estimated), a pose sensor on every other segment (placement and rotation estimated, the rotation's x
    component known), an orientation sensor on every third, and an accelerometer, a gyroscope and a magnetometer
    on every third, so that the kinds' rows interleave."""
    out = []
    for k in range(body.nsegments):
        for j in range(2):
            out.append(Marker(name=f"M{k}_{j}", segment=k, mean=rng.normal(size=3) * 0.08,
                              std=np.full(3, 0.01), noise=np.full(3, 0.004 + 0.002 * j)))
            if len(out) % 4 == 3:
                c = int(rng.integers(body.ncoords))
                out.append(Goniometer(name=f"G{len(out)}", segment=-1, mean=np.array([1.0, 0.0]),
                                      std=np.array([0.05, 0.02]), noise=np.array([0.01]), extra={"coord": c}))
        if k % 2 == 1:
            out.append(Pose(name=f"P{k}", segment=k, mean=np.r_[rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.3],
                            std=np.array([0.01, 0.01, 0.01, 0.0, 0.05, 0.05]),
                            noise=np.array([0.003, 0.003, 0.003, 0.02, 0.02, 0.02])))
        if k % 3 == 0:
            out.append(Orientation(name=f"O{k}", segment=k, mean=np.r_[rng.normal(size=3) * 0.3, 0.4],
                                   std=np.array([0.05, 0.0, 0.05, 0.1]), noise=np.full(3, 0.015)))
        if k % 3 == 1:
            out.append(Gyro(name=f"Y{k}", segment=k, mean=np.r_[rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.01],
                            std=np.array([0.05, 0.05, 0.0, 0.01, 0.01, 0.01]), noise=np.full(3, 0.01)))
            out.append(Accel(name=f"A{k}", segment=k,
                             mean=np.r_[rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.1],
                             std=np.array([0.01, 0.01, 0.01, 0.05, 0.0, 0.05, 0.1, 0.1, 0.1]), noise=np.full(3, 0.1)))
            out.append(Magnetometer(name=f"B{k}", segment=k,
                                    mean=np.r_[rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.01, 1.1],
                                    std=np.array([0.05, 0.0, 0.05, 0.01, 0.01, 0.0, 0.05]), noise=np.full(3, 0.01)))
    return tuple(out)


def _reading(sensor, rng) -> np.ndarray:
    if sensor.kind == "goniometer":
        return rng.normal(size=1) * 0.05 + 1.0
    if sensor.kind == "accel":
        return rng.normal(size=3) * 2.0 + np.array([0.0, 0.0, 9.81])
    if sensor.kind in ("pose", "orientation"):  # (a position and) a unit quaternion within about 60 deg of the identity
        q = np.r_[1.0, rng.normal(size=3) * 0.3]
        q = q / np.linalg.norm(q)
        return np.r_[rng.normal(size=3) * 0.05, q] if sensor.kind == "pose" else q
    return rng.normal(size=3) * 0.05


def _with_offset_stds(body: Body) -> Body:
    """The body with every joint offset estimated (prior std 2 cm) where it was not, and an earth field for the
    magnetometers."""
    segs = tuple(replace(s, offset_std=np.where(np.asarray(s.offset_std) > 0, s.offset_std, 0.02))
                 for s in body.segments)
    return Body(body.name, segs, body.gravity, np.array([0.2, 0.05, -0.4]))


def _case(name: str, calibration: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    body = _with_offset_stds(_body(name))
    sensors = _sensors(body, rng)
    options = EstimationOptions(calibration=calibration)
    layout = build_layout(body, sensors, options, None)
    X0, P0 = initial_state(layout, options)
    X = X0 + rng.normal(size=X0.shape) * np.sqrt(np.diag(P0)) * 0.7
    # a reading for every sensor (random: the comparison needs no fit; a test takes a frame without some of them)
    present = [(i, _reading(s, rng)) for i, s in enumerate(sensors)]
    return layout, X, present, rng


def _frames(layout, present, use_params):
    fast = _Frame(layout, present, use_params)
    ref = _Frame(layout, present, use_params)
    ref.compiled = None
    return fast, ref


@pytest.mark.parametrize("name", ["gait2354", "rajagopal", "arm26", "fullbody", "arm7", "mixed"])
@pytest.mark.parametrize("calibration", ["all", "off"])
def test_a_compiled_frame_equals_the_array_path(name, calibration):
    layout, X, present, rng = _case(name, calibration)
    subset = [present[i] for i in sorted(rng.choice(len(present), size=len(present) * 2 // 3, replace=False))]
    for readings in (present, subset):
        for use_params in (True, False):
            fast, ref = _frames(layout, readings, use_params)
            assert fast.compiled is not None  # every joint planned, every sensor a marker or a goniometer
            for scale in (1.0, 3.0):  # the state drawn from the prior, and far from it (large angles)
                Xs = X.copy()
                Xs[: layout.n] *= scale
                r, H = fast.measure(Xs)
                r0, H0 = ref.measure(Xs)
                tol = 1e-12 * max(1.0, float(np.max(np.abs(H0))))
                np.testing.assert_allclose(r, r0, rtol=0, atol=1e-12 * max(1.0, float(np.max(np.abs(r0)))))
                np.testing.assert_allclose(H, H0, rtol=0, atol=tol)
                np.testing.assert_allclose(fast.alpha_jacobian(Xs), ref.alpha_jacobian(Xs), rtol=0, atol=tol)
                if use_params and layout.nparams:
                    assert np.max(np.abs(H0[:, layout.beta])) > 0  # the parameters' columns are checked too


@pytest.mark.parametrize("name", ["fullbody", "mixed", "arm7"])
def test_the_compiled_jacobian_is_the_derivative_of_the_residuals(name):
    """``r = (z − x(X)) / σ``, so ``∂r/∂X = −H``: central differences over the coordinates and the parameters."""
    layout, X, present, _ = _case(name, "all", seed=3)
    frame = _Frame(layout, present, True)
    assert frame.compiled is not None
    _, H = frame.measure(X)
    cols = list(range(layout.size))  # coordinates, rates (the gyroscopes and accelerometers), parameters
    fd = np.empty((frame.m, len(cols)))
    for j, c in enumerate(cols):
        e = np.zeros(layout.size)
        e[c] = 1e-6
        fd[:, j] = -(frame.measure(X + e)[0] - frame.measure(X - e)[0]) / 2e-6
    np.testing.assert_allclose(H[:, cols], fd, rtol=0, atol=2e-6 * max(1.0, float(np.max(np.abs(fd)))))
    assert np.any(H[:, layout.n : 2 * layout.n]) and np.any(H[:, 2 * layout.n : 3 * layout.n])  # (rates read)


def test_frames_the_kernel_does_not_take_use_the_array_path():
    from kinefuse.model.body import Segment
    from kinefuse.model.joints import Joint
    from kinefuse.sensors.registry import build_model

    # a sensor type of the user's own (kinefuse.sensors.registry.register_sensor_type; here a subclass of the
    # marker, which may read differently) beside a marker
    class Custom(Marker):
        kind = "custom_marker"

    spec = {"model": {"name": "custom"},
            "segments": [{"name": "a", "parent": "world", "joint": "ball", "offset": [0.0, 0.0, 1.0]}],
            "sensors": [{"name": "m", "type": "marker", "segment": "a", "position": [0.1, 0.0, 0.0], "noise": 0.003}]}
    model = build_model(parse_spec(spec))
    sensors = model.sensors + (Custom(name="c", segment=0, mean=np.zeros(3), std=np.full(3, 0.01),
                                      noise=np.full(3, 0.003)),)
    layout = build_layout(model.body, sensors, EstimationOptions(), None)
    present = [(i, np.zeros(3)) for i in range(2)]
    assert _Frame(layout, present, True).compiled is None
    assert _Frame(layout, present[:1], True).compiled is not None  # the marker alone is taken
    # a joint the plan leaves to Joint.jet (an axis that is not a unit vector), with markers
    seg = Segment("a", -1, Joint("hinge", ("angle",), axis=(0.0, 0.0, 2.0)), np.zeros(3), np.zeros(3), np.zeros(3),
                  np.zeros(1), np.ones(1))
    body = Body("b", (seg,))
    sensors = _sensors(body, np.random.default_rng(1))
    layout = build_layout(body, sensors, EstimationOptions(), None)
    frame = _Frame(layout, [(i, np.zeros(s.dim)) for i, s in enumerate(sensors)], True)
    assert frame.compiled is None


def test_a_non_finite_state_takes_the_array_path():
    layout, X, present, _ = _case("fullbody", "all")
    fast, ref = _frames(layout, present, True)
    X = X.copy()
    X[layout.n - 1] = np.nan  # a coordinate of the last segment (the NaN reaches only what it moves)
    assert compiled.evaluate(fast.compiled, layout, X, True) is None
    r, H = fast.measure(X)
    r0, H0 = ref.measure(X)
    np.testing.assert_array_equal(r, r0)
    np.testing.assert_array_equal(H, H0)
    assert np.isnan(r).any() and np.isfinite(r).any()


def _fused_orientations():
    """fullbody with a fused IMU orientation on every segment instead of its markers (rotations 0.05 rad and
    headings 0.1 rad from the prior)."""
    import tomllib
    from importlib.resources import files

    from kinefuse.sensors import load_model

    spec = tomllib.loads(files("kinefuse.model.builtin").joinpath("fullbody.toml").read_text())
    spec.pop("estimation", None)
    spec["sensors"] = [{"name": f"{seg['name']}_ori", "type": "orientation", "segment": seg["name"],
                        "rotation_std": 0.05, "heading_std": 0.1, "noise": 0.01} for seg in spec["segments"]]
    return load_model(spec)


def _inertial_sensors():
    """fullbody with an accelerometer and a gyroscope per segment instead of its markers (placements 2 cm and
    rotations 0.05 rad from the prior, gyroscope biases; tests/test_imu_estimation.py's model): frames with rates."""
    from test_imu_estimation import fullbody_imus

    return fullbody_imus()


def _builtin(name):
    from kinefuse.sensors import load_model

    return lambda: load_model(name)


@pytest.mark.parametrize("make, seed", [(_builtin("fullbody"), 2), (_builtin("arm7"), 2), (_fused_orientations, 4),
                                        (_inertial_sensors, 5)],
                         ids=["fullbody", "arm7", "fused-orientations", "inertial-sensors"])
def test_the_filter_gives_the_same_estimates_both_ways(monkeypatch, make, seed):
    """Simulated fullbody (markers), arm7 (pose sensors), a fullbody of fused orientations and one of accelerometers
    and gyroscopes, 1 s at 60 Hz, calibration drawn from its priors: the filter with the compiled frames and with
    the array path; the estimates agree to 1e-8 of their stds (rounding, carried through the LM iterations), the
    iterations are the same."""
    from kinefuse.api import estimate
    from kinefuse.sim.simulate import SimOptions, simulate

    model = make()
    sim = simulate(model, SimOptions(duration=1.0, rate=60.0, seed=seed))
    fast = estimate(model, sim.recording).output
    assert compiled.frame_statics(fast.layout, tuple(range(len(model.sensors)))) is not None  # (the kernel's frames)
    monkeypatch.setattr(compiled, "ENABLED", False)
    ref = estimate(model, sim.recording).output
    assert np.max(np.abs(fast.mean - ref.mean) / ref.std) < 1e-8
    np.testing.assert_allclose(fast.std, ref.std, rtol=1e-8)
    np.testing.assert_array_equal(fast.iterations, ref.iterations)


def test_the_kernel_is_used_on_marker_frames():
    """The plan is built for a marker frame, so the speed the benchmarks report is the compiled path's."""
    layout, _, present, _ = _case("gait2354", "all")
    assert _Frame(layout, present, True).compiled is not None
    assert Path(compiled.__file__).name == "compiled.py"


def test_without_a_place_to_cache_the_kernel_every_frame_takes_the_array_path(tmp_path):
    """Where numba can cache machine code nowhere (here: no cache locator at all), the kernel is not built and the
    filter runs on the array path, with the same estimates; a fresh process, so that this one's kernel is not
    reused."""
    script = tmp_path / "no_cache.py"
    script.write_text(
        "import numpy as np\n"
        "from numba.core import caching\n"
        "(getattr(caching, 'CacheImpl', None) or caching._CacheImpl)._locator_classes = []\n"
        "from kinefuse.api import estimate\n"
        "from kinefuse.estimation import compiled\n"
        "from kinefuse.sensors import load_model\n"
        "from kinefuse.sim.simulate import SimOptions, simulate\n"
        "model = load_model('arm7')\n"
        "sim = simulate(model, SimOptions(duration=0.5, rate=50.0, seed=1))\n"
        "res = estimate(model, sim.recording)\n"
        "assert compiled._get_kernel() is False\n"
        "np.save('mean.npy', res.output.mean)\n")
    import subprocess
    import sys

    subprocess.run([sys.executable, str(script)], cwd=tmp_path, check=True)
    from kinefuse.api import estimate
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model("arm7")
    ref = estimate(model, simulate(model, SimOptions(duration=0.5, rate=50.0, seed=1)).recording).output
    assert np.max(np.abs(np.load(tmp_path / "mean.npy") - ref.mean) / ref.std) < 1e-8


@pytest.mark.parametrize("use_params", [True, False])
@pytest.mark.parametrize("kinds", [("marker",), ("marker", "goniometer", "pose", "orientation"), None])
def test_the_frames_columns_hold_every_nonzero_of_its_jacobian(kinds, use_params):
    """``_Frame.columns`` (the blocks the update's products take, ``update.times_P``): the Jacobian is exactly zero
    outside them, compiled and on the array path, for frames without rates (markers; every kind but the inertial
    ones) and with them (every kind); and the blockwise products equal the whole ones to rounding."""
    from kinefuse.estimation.update import times_Ht, times_P

    layout, X, present, rng = _case("mixed", "all", seed=5)
    if kinds is not None:
        present = [(i, z) for i, z in present if layout.sensors[i].kind in kinds]
    for frame in _frames(layout, present, use_params):
        _, H = frame.measure(X)
        outside = np.ones(layout.size, bool)
        for c in frame.columns:
            outside[c] = False
        assert outside.any() == (kinds is not None or not use_params)
        assert H.any() and not H[:, outside].any()
        P = rng.normal(size=(layout.size, layout.size))
        P = P @ P.T
        HP = times_P(H, P, frame.columns)
        np.testing.assert_allclose(HP, H @ P, rtol=1e-12, atol=1e-12 * np.abs(H @ P).max())
        np.testing.assert_allclose(times_Ht(HP, H, frame.columns), HP @ H.T, rtol=1e-12,
                                   atol=1e-12 * np.abs(HP @ H.T).max())
