"""Every analytic Jacobian against central finite differences, for every joint and sensor type, at random,
near-zero and large (|θ| close to π) rotations."""

import numpy as np
import pytest

from kinefuse.model.kinematics import forward
from kinefuse.sensors import DerivativeError, FrameState, Sensor, check_derivatives, load_model, numerical_jacobian

RTOL = 1e-6
ATOL = 1e-6  # finite differences with step 1e-6 on O(1..100) readings

ALL_JOINTS = {
    "model": {"name": "alljoints", "magnetic_field": [0.2, 0.05, -0.4]},
    "segments": [
        {"name": "root", "joint": "free", "offset": [0.1, -0.2, 1.0], "frame": [0.1, 0.2, -0.3]},
        {"name": "ball", "parent": "root", "joint": "ball", "offset": [0.0, 0.2, 0.3], "offset_std": 0.02,
         "frame": [0.3, -0.1, 0.2]},
        {"name": "eul", "parent": "ball", "joint": "euler", "sequence": "zxy", "offset": [0.3, 0.0, 0.0],
         "offset_std": 0.02},
        {"name": "rep", "parent": "eul", "joint": "euler", "sequence": "zxz", "coords": ["a", "b", "c"],
         "offset": [0.0, 0.0, -0.2], "offset_std": [0.01, 0.02, 0.03]},
        {"name": "ax2", "parent": "rep", "joint": "axis2", "offset": [0.2, 0.05, 0.0], "offset_std": 0.01,
         "frame": [0.0, 0.4, 0.0]},
        {"name": "hin", "parent": "ax2", "joint": "hinge", "axis": [1.0, 2.0, -0.5], "offset": [0.1, 0.0, 0.1],
         "offset_std": 0.01},
        {"name": "fix", "parent": "hin", "joint": "fixed", "offset": [0.0, 0.1, 0.0], "offset_std": 0.01,
         "frame": [0.5, 0.0, 0.5]},
        {"name": "one", "parent": "root", "joint": "euler", "sequence": "y", "offset": [-0.1, 0.0, -0.3]},
    ],
    "sensors": [],
}
KINDS = {
    "marker": {"position": [0.02, 0.03, -0.05], "position_std": 0.02, "noise": 0.005},
    "pose": {"position": [0.02, -0.03, 0.04], "position_std": 0.02, "rotation": [0.3, -0.2, 0.5],
             "rotation_std": 0.05, "noise": {"position": 0.002, "rotation": 0.01}},
    "gyro": {"rotation": [0.2, 0.1, -0.3], "rotation_std": 0.05, "bias": [0.01, -0.02, 0.0], "bias_std": 0.01,
             "noise": 0.01},
    "accel": {"position": [0.05, 0.01, -0.02], "position_std": 0.02, "rotation": [-0.4, 0.3, 0.2],
              "rotation_std": 0.05, "bias": [0.1, 0.0, -0.1], "bias_std": 0.05, "noise": 0.05},
    "magnetometer": {"rotation": [0.1, 0.5, -0.2], "rotation_std": 0.05, "bias": [0.05, -0.1, 0.02],
                     "bias_std": 0.05, "gain": 0.8, "gain_std": 0.1, "noise": 0.01},
    "orientation": {"rotation": [0.3, 0.2, 0.1], "rotation_std": 0.05, "heading": 0.7, "heading_std": 1.0,
                    "noise": 0.01},
}
for seg in ("root", "ball", "eul", "rep", "ax2", "hin", "fix", "one"):
    for kind, fields in KINDS.items():
        ALL_JOINTS["sensors"].append({"name": f"{seg}_{kind}", "type": kind, "segment": seg, **fields})
for joint, coord in (("eul", "x"), ("rep", "c"), ("hin", "angle"), ("ball", "ry")):
    ALL_JOINTS["sensors"].append({"name": f"{joint}_gonio", "type": "goniometer", "joint": joint, "coord": coord,
                                  "gain": 1.1, "gain_std": 0.05, "bias": 0.02, "bias_std": 0.05, "noise": 0.01})

MODEL = load_model(ALL_JOINTS)
BODY = MODEL.body


def _rotation_block(rng, regime):
    """Three exp-map-like coordinates in a regime: random, near zero, or with |r| close to π."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    if regime == "random":
        return rng.uniform(-1.5, 1.5, 3)
    if regime == "zero":
        return d * 1e-7
    return d * (np.pi - 1e-3)


def state_for(regime, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.2, 1.2, BODY.ncoords)
    if regime != "random":
        for k, seg in enumerate(BODY.segments):
            sl = BODY.coord_slice(k)
            if seg.joint.type in ("ball", "free"):
                q[sl.stop - 3 : sl.stop] = _rotation_block(rng, regime)
            elif seg.joint.type == "axis2":
                r = _rotation_block(rng, regime)[:2]
                q[sl] = r / np.linalg.norm(r) * np.linalg.norm(_rotation_block(rng, regime))
            elif seg.joint.type in ("euler", "hinge"):
                q[sl] = 1e-7 * rng.normal(size=seg.joint.ncoords) if regime == "zero" else \
                    rng.choice([-1, 1], seg.joint.ncoords) * (np.pi - 1e-3)
    qd = rng.normal(0, 1.5, BODY.ncoords)
    qdd = rng.normal(0, 5.0, BODY.ncoords)
    offsets = BODY.offsets + rng.normal(0, 0.02, BODY.offsets.shape)
    return FrameState(q, qd, qdd, offsets)


def _params(sensor, seed):
    rng = np.random.default_rng(seed)
    return sensor.mean + rng.normal(0, 1, sensor.mean.shape) * np.maximum(sensor.std, 0.01)


@pytest.mark.parametrize("regime", ["random", "zero", "large"])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_sensor_jacobian_matches_finite_differences(regime, seed):
    state = state_for(regime, seed)
    kin = state.kinematics(BODY)
    rng = np.random.default_rng(100 + seed)
    for sensor in MODEL.sensors:
        params = _params(sensor, seed)
        # a reading off the prediction (exercises Jl^-1(r) for orientations) and the prediction itself
        pred = sensor.predict(BODY, kin, params)
        z_off = sensor.add_noise(pred, rng.normal(0, 0.2, sensor.tangent_dim))
        if sensor.kind in ("pose", "orientation"):
            z_off[..., -4:] *= -1  # the sign of a quaternion reading is arbitrary
        for z in (None, z_off):
            check_derivatives(sensor, BODY, state, params, z, rtol=RTOL, atol=ATOL)


def test_jacobians_touch_only_declared_blocks():
    state = state_for("random", 3)
    kin = state.kinematics(BODY)
    for sensor in MODEL.sensors:
        H = sensor.jacobian(BODY, state, kin, _params(sensor, 3))
        F = numerical_jacobian(sensor, BODY, state, _params(sensor, 3))
        for block in ("q", "qd", "qdd", "offset", "params"):
            if block not in sensor.blocks:
                assert H.get(block) is None
                assert np.max(np.abs(F.get(block)), initial=0.0) < 1e-8, (sensor.name, block)


def test_chain_sparsity_of_marker_jacobian():
    """A marker on the 'one' branch does not depend on the coordinates of the other branch."""
    state = state_for("random", 4)
    kin = state.kinematics(BODY)
    s = MODEL.sensor("one_marker")
    H = s.jacobian(BODY, state, kin, s.mean)
    other = [i for i, name in enumerate(BODY.coord_names) if name.split(".")[0] in ("ball", "eul", "rep", "ax2", "hin")]
    assert np.all(H.q[:, other] == 0)
    assert np.any(H.q[:, BODY.coord_index("one.y")] != 0)


def test_check_derivatives_raises_with_worst_entry():
    class Broken(Sensor):
        kind = "broken"
        components = ("x", "y", "z")
        param_names = ("position.x", "position.y", "position.z")

        def predict(self, body, kin, params):
            return kin.p[..., self.segment, :] * 2.0

        def jacobian(self, body, state, kin, params, z=None):
            H = numerical_jacobian(self, body, state, params, z)
            H.q[1, 4] += 0.5
            return H

    s = Broken(name="b", segment=2, mean=np.zeros(3), std=np.zeros(3), noise=np.ones(3))
    with pytest.raises(DerivativeError, match=r"residual\[1\] / d q\[4\]"):
        check_derivatives(s, BODY, state_for("random", 5), s.mean)


def test_user_sensor_without_jacobian_uses_finite_differences():
    class Height(Sensor):
        kind = "height"
        components = ("z",)
        param_names = ()

        def predict(self, body, kin, params):
            return kin.p[..., self.segment, 2:3]

    s = Height(name="h", segment=5, mean=np.zeros(0), std=np.zeros(0), noise=np.ones(1))
    state = state_for("random", 6)
    H = s.jacobian(BODY, state, state.kinematics(BODY), s.mean)
    # the height of segment 5 depends on the root translation tz with slope 1
    assert H.q[0, BODY.coord_index("root.tz")] == pytest.approx(1.0, abs=1e-8)
    assert H.q[0, BODY.coord_index("one.y")] == pytest.approx(0.0, abs=1e-12)


def test_vectorised_prediction_equals_single_frames():
    states = [state_for("random", s) for s in range(4)]
    Q = np.array([s.q for s in states])
    Qd = np.array([s.qd for s in states])
    Qdd = np.array([s.qdd for s in states])
    O = np.array([s.offsets for s in states])
    kin_all = forward(BODY, Q, Qd, Qdd, O)
    for sensor in MODEL.sensors:
        P = np.array([_params(sensor, t) for t in range(4)])
        batch = sensor.predict(BODY, kin_all, P)
        for t, st in enumerate(states):
            single = sensor.predict(BODY, st.kinematics(BODY, columns=False), P[t])
            np.testing.assert_allclose(batch[t], single, rtol=0, atol=1e-12, err_msg=sensor.name)


def test_evaluate_many_equals_one_sensor_at_a_time():
    """The vectorised group evaluations (markers, goniometers) and the default loop give each sensor's own
    residual and Jacobian blocks, stacked; a type that reads no rate gives the same from the kinematics without
    rates (the filter's path for its frames)."""
    state = state_for("random", 7)
    kin = state.kinematics(BODY)
    lean = forward(BODY, state.q, None, None, state.offsets, columns=True, rates=False)
    rng = np.random.default_rng(7)
    by_type = {}
    for s in MODEL.sensors:
        by_type.setdefault(type(s), []).append(s)
    for cls, group in by_type.items():
        params = [_params(s, 7) for s in group]
        zs = [s.add_noise(s.predict(BODY, kin, p), rng.normal(0, 0.1, s.tangent_dim)) for s, p in zip(group, params)]
        r, blocks, own = cls.evaluate_many(group, BODY, state, kin, params, zs)
        if not any(s_.reads_rates for s_ in group):
            r2, blocks2, own2 = cls.evaluate_many(group, BODY, state, lean, params, zs)
            np.testing.assert_allclose(r2, r, rtol=0, atol=1e-12)
            for b in blocks:
                assert (blocks2[b] is None) == (blocks[b] is None)
                if blocks[b] is not None:
                    np.testing.assert_allclose(blocks2[b], blocks[b], rtol=0, atol=1e-12, err_msg=f"{cls} {b}")
            np.testing.assert_allclose(np.array([np.asarray(o) for o in own2]), np.array([np.asarray(o) for o in own]),
                                       rtol=0, atol=1e-12)
        start = 0
        for s, p, z, Jp in zip(group, params, zs, own):
            rows = slice(start, start + s.tangent_dim)
            start += s.tangent_dim
            np.testing.assert_allclose(r[rows], s.residual(z, s.predict(BODY, kin, p)), atol=1e-12)
            J = s.jacobian(BODY, state, kin, p, z)
            for b in ("q", "qd", "qdd", "offset"):
                if J.get(b) is not None:
                    np.testing.assert_allclose(blocks[b][rows], J.get(b), atol=1e-12, err_msg=f"{s.name} {b}")
                elif blocks[b] is not None:
                    assert np.all(blocks[b][rows] == 0)
            np.testing.assert_allclose(Jp, J.params, atol=1e-12)
