"""Smooth random trajectories: exact derivatives, ranges, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.model.spec import SpecError, parse_spec
from kinefuse.sim.trajectory import DEFAULT_HALF_WIDTH, coordinate_ranges, smooth_trajectory

SPEC = {
    "model": {"name": "test"},
    "segments": [
        {"name": "trunk", "parent": "world", "joint": "free", "offset": [0.0, 0.0, 1.0],
         "initial": [0.1, -0.2, 0.05, 0.0, 0.3, -0.1]},
        {"name": "upper", "parent": "trunk", "joint": "ball", "offset": [0.0, 0.2, 0.3]},
        {"name": "fore", "parent": "upper", "joint": "hinge", "offset": [0.0, 0.0, -0.3],
         "range": [[0.1, 2.5]]},
        {"name": "hand", "parent": "fore", "joint": "euler", "sequence": "zx", "offset": [0.0, 0.0, -0.25],
         "initial": [0.2, -0.1]},
        {"name": "thumb", "parent": "hand", "joint": "axis2", "offset": [0.0, 0.0, -0.05],
         "range": [[-0.5, 0.1], [0.0, 0.4]]},
        {"name": "tip", "parent": "thumb", "joint": "fixed", "offset": [0.0, 0.0, -0.02]},
    ],
}


@pytest.fixture(scope="module")
def body():
    return parse_spec(SPEC).body


def test_shapes_and_time_axis(body):
    t, q, qd, qdd = smooth_trajectory(body, 2.5, 40.0, np.random.default_rng(0))
    assert body.ncoords == 6 + 3 + 1 + 2 + 2
    np.testing.assert_array_equal(t, np.arange(100) / 40.0)
    for a in (q, qd, qdd):
        assert a.shape == (100, body.ncoords) and a.dtype == np.float64
    t, q, _, _ = smooth_trajectory(body, 0.999, 100.0, np.random.default_rng(0))
    assert t.shape == (100,)  # round(duration * rate)


def test_ranges(body):
    r = coordinate_ranges(body)
    names = body.coord_names
    lo = dict(zip(names, r[:, 0]))
    hi = dict(zip(names, r[:, 1]))
    assert (lo["trunk.tx"], hi["trunk.tx"]) == pytest.approx((0.0, 0.2))  # 0.1 ± 0.1 m
    assert (lo["trunk.ry"], hi["trunk.ry"]) == pytest.approx((0.1, 0.5))  # 0.3 ± 0.2 rad
    assert (lo["upper.rx"], hi["upper.rx"]) == pytest.approx((-0.5, 0.5))
    assert (lo["fore.angle"], hi["fore.angle"]) == pytest.approx((0.1, 2.5))
    assert (lo["hand.z"], hi["hand.z"]) == pytest.approx((0.2 - DEFAULT_HALF_WIDTH["euler"], 0.7))
    assert (lo["thumb.ry"], hi["thumb.ry"]) == pytest.approx((-0.5, 0.1))
    assert (lo["thumb.rz"], hi["thumb.rz"]) == pytest.approx((0.0, 0.4))


@pytest.mark.parametrize("seed", range(5))
def test_stays_inside_ranges_and_uses_them(body, seed):
    t, q, _, _ = smooth_trajectory(body, 60.0, 100.0, np.random.default_rng(seed))
    r = coordinate_ranges(body)
    assert np.all(q > r[:, 0]) and np.all(q < r[:, 1])
    # it moves: over a minute each coordinate covers a good part of its range
    assert np.all(np.ptp(q, axis=0) > 0.2 * (r[:, 1] - r[:, 0]))


def test_derivatives_match_central_differences(body):
    rate = 10_000.0  # fine grid: h = 1e-4 s
    t, q, qd, qdd = smooth_trajectory(body, 3.0, rate, np.random.default_rng(7))
    h = 1.0 / rate
    qd_fd = (q[2:] - q[:-2]) / (2 * h)
    qdd_fd = (q[2:] - 2 * q[1:-1] + q[:-2]) / h**2
    # truncation O(h^2 w^3 a) ~ 1e-7 relative; rounding ~ eps |q| / h^2 ~ 2e-8 for qdd
    scale_d = np.max(np.abs(qd), axis=0)
    scale_dd = np.max(np.abs(qdd), axis=0)
    assert np.max(np.abs(qd_fd - qd[1:-1]) / scale_d) < 1e-6
    assert np.max(np.abs(qdd_fd - qdd[1:-1]) / scale_dd) < 1e-4
    # and qdd is the derivative of qd
    qdd_from_qd = (qd[2:] - qd[:-2]) / (2 * h)
    assert np.max(np.abs(qdd_from_qd - qdd[1:-1]) / scale_dd) < 1e-6


def test_deterministic_for_a_seed_and_different_across_seeds(body):
    a = smooth_trajectory(body, 5.0, 50.0, np.random.default_rng(42))
    b = smooth_trajectory(body, 5.0, 50.0, np.random.default_rng(42))
    c = smooth_trajectory(body, 5.0, 50.0, np.random.default_rng(43))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a[1:], c[1:]):
        assert not np.allclose(x, y)
        assert np.all(np.any(x != y, axis=0))  # every coordinate differs


def test_frequencies_stay_in_band(body):
    # the spectrum of a long trajectory has no energy above 1 Hz (beyond leakage)
    rate, duration = 20.0, 400.0
    t, q, _, _ = smooth_trajectory(body, duration, rate, np.random.default_rng(3))
    spec = np.abs(np.fft.rfft((q - q.mean(0)) * np.hanning(len(t))[:, None], axis=0)) ** 2
    f = np.fft.rfftfreq(len(t), 1 / rate)
    assert np.all(spec[f > 1.1].sum(0) < 1e-6 * spec.sum(0))


def test_body_without_coordinates():
    body = parse_spec({"model": {"name": "box"}, "segments": [{"name": "box", "joint": "fixed"}]}).body
    t, q, qd, qdd = smooth_trajectory(body, 1.0, 10.0, np.random.default_rng(0))
    assert q.shape == qd.shape == qdd.shape == (10, 0)


@pytest.mark.parametrize(
    "kwargs",
    [dict(duration=0.0), dict(duration=-1.0), dict(rate=0.0), dict(rate=np.nan), dict(duration=0.001, rate=10.0),
     dict(n_waves=0), dict(n_waves=1.5)],
)
def test_bad_arguments(body, kwargs):
    args = dict(duration=1.0, rate=10.0, n_waves=4) | kwargs
    with pytest.raises(SpecError):
        smooth_trajectory(body, args["duration"], args["rate"], np.random.default_rng(0), args["n_waves"])


# ------------------------------------------------------------------------ white-jerk random trajectories


def test_random_trajectory_has_the_stated_statistics(body):
    """Over 400 s: each coordinate's mean and std are the range's centre and a sixth of its width; the
    acceleration's increments have the variance of white jerk (σ² dt, less the pole's damping); the rates are
    the derivatives of the coordinates (the sampled process is exact, not differentiated numerically)."""
    from kinefuse.sim.trajectory import random_trajectory

    rate, sigma = 200.0, 50.0
    t, q, qd, qdd = random_trajectory(body, 400.0, rate, np.random.default_rng(1), sigma)
    r = coordinate_ranges(body)
    target = (r[:, 1] - r[:, 0]) / 6
    np.testing.assert_allclose(q.std(0) / target, 1.0, atol=0.15)
    np.testing.assert_allclose((q.mean(0) - r.mean(1)) / target, 0.0, atol=0.3)
    dt = 1 / rate
    ratio = np.var(np.diff(qdd, axis=0), 0) / (sigma**2 * dt)
    assert np.all((ratio > 0.75) & (ratio < 1.1)), ratio
    # q(t+dt) - q(t) = ∫ qd: the trapezoid of qd with the qdd correction is exact to O(dt^3 jerk)
    dq = np.diff(q, axis=0)
    trap = dt * (qd[1:] + qd[:-1]) / 2 - dt**2 * (qdd[1:] - qdd[:-1]) / 12
    assert np.max(np.abs(dq - trap) / q.std(0)) < 1e-3
    a, b = random_trajectory(body, 2.0, 50.0, np.random.default_rng(7)), random_trajectory(
        body, 2.0, 50.0, np.random.default_rng(7))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(SpecError, match="jerk_std must be positive"):
        random_trajectory(body, 1.0, 10.0, np.random.default_rng(0), 0.0)
