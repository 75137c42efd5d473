"""The Grassia flip r -> r (1 - 2π/|r|): the same rotation, and its rates follow the map exactly."""

import numpy as np

from kinefuse.estimation.reparam import flip
from kinefuse.model import rotations as rot


def test_flip_is_the_same_rotation_and_maps_the_rates_exactly():
    rng = np.random.default_rng(0)
    for _ in range(20):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        r = u * rng.uniform(3.2, 6.0)
        rd, rdd = rng.normal(size=3), rng.normal(size=3)
        out = flip(r, rd, rdd)
        r2, rd2, rdd2 = out[:3], out[3:6], out[6:]
        np.testing.assert_allclose(rot.exp(r2), rot.exp(r), atol=1e-12)
        assert np.linalg.norm(r2) < np.pi + 1e-12 or np.linalg.norm(r) > 2 * np.pi
        # r'(t) = g(r(t)) along r(t) = r + rd t + rdd t²/2: central differences in t
        g = lambda t: flip(r + rd * t + rdd * t * t / 2, rd, rdd)[:3]  # noqa: E731
        h = 1e-4
        np.testing.assert_allclose(rd2, (g(h) - g(-h)) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(rdd2, (g(h) - 2 * g(0.0) + g(-h)) / h**2, atol=1e-4)
        # and the angular velocity of the rotation is unchanged: Jl(r) ṙ = Jl(r') ṙ'
        np.testing.assert_allclose(rot.left_jacobian(r2) @ rd2, rot.left_jacobian(r) @ rd, atol=1e-10)
