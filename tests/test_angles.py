"""Anatomical angles of ball joints: an intrinsic Euler sequence of the exp-map estimate, with delta-method
error bars, checked against scipy and against Monte Carlo sampling of the exp-map posterior."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinefuse.analysis.angles import euler_angles, euler_with_std


@pytest.mark.parametrize("sequence", ["zxy", "xyz", "yxz"])
def test_euler_angles_rebuild_the_rotation(sequence):
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.6, (50, 3))
    e = euler_angles(r, sequence)
    R = np.eye(3)[None].repeat(50, 0)
    for i, axis in enumerate(sequence):  # intrinsic: R = R_a(e0) R_b(e1) R_c(e2)
        R = R @ Rotation.from_rotvec(np.eye(3)["xyz".index(axis)] * e[:, i : i + 1]).as_matrix()
    np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=1e-12)


def test_delta_method_matches_monte_carlo():
    rng = np.random.default_rng(1)
    r = np.array([[0.4, -0.3, 0.2], [-0.8, 0.5, 0.1]])
    A = rng.normal(size=(2, 3, 3)) * 0.01
    cov = A @ np.swapaxes(A, 1, 2) + 1e-5 * np.eye(3)
    e, sd, C = euler_with_std(r, cov, "zxy")
    for t in range(2):
        samples = rng.multivariate_normal(r[t], cov[t], size=40000)
        es = euler_angles(samples, "zxy")
        np.testing.assert_allclose(es.std(0), sd[t], rtol=0.03)
        np.testing.assert_allclose(np.cov(es.T), C[t], atol=0.05 * np.abs(C[t]).max())
        np.testing.assert_allclose(es.mean(0), e[t], atol=3 * sd[t].max() / np.sqrt(40000) + 1e-4)


def test_rejects_bad_sequence():
    with pytest.raises(ValueError, match="3 letters"):
        euler_angles(np.zeros(3), "zx")
