"""The block-sparse bases of the estimated and the held parameter combinations (observability.block_bases): the
same two subspaces as the eigenvectors, orthonormal, sparse on fullbody, and a filter whose estimates and stds
do not depend on which of the two bases it runs in."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation import filter as kf
from kinefuse.estimation.observability import block_bases, unobservable_basis
from kinefuse.estimation.options import EstimationOptions
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate


@pytest.mark.parametrize("name", ["fullbody", "arm7"])
def test_the_same_subspaces_in_orthonormal_block_sparse_bases(name):
    model = load_model(name)
    L = kf.build_layout(model.body, model.sensors, EstimationOptions())
    params = L.params
    N0, G0, _ = unobservable_basis(model.body, model.sensors, params)
    N, G = block_bases(N0, G0)
    assert N.shape == N0.shape and G.shape == G0.shape and G.shape[1] > 0
    B = np.hstack([N, G])
    np.testing.assert_allclose(B.T @ B, np.eye(B.shape[1]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(G @ G.T, G0 @ G0.T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(N @ N.T, N0 @ N0.T, rtol=0, atol=1e-9)
    # the layout runs in them; the eigenvectors mix every parameter, these a group's own
    np.testing.assert_array_equal(L.N, N)
    assert np.mean(np.abs(N0) > 1e-12) > 0.5
    if name == "fullbody":
        assert np.mean(N != 0) < 0.1
    # a parameter that no held combination touches is a unit vector of N
    free = np.flatnonzero(np.abs(G0 @ G0.T).max(1) < 1e-9)
    assert free.size and all(np.sum(N[i] != 0) == 1 and abs(np.abs(N[i]).max() - 1.0) < 1e-15 for i in free)


def test_groups_that_do_not_split_cleanly_keep_the_bases():
    """With a threshold that cuts a held combination in two (its projector's groups are then not projectors),
    the bases come back unchanged; with the default threshold the same combination is one group."""
    g = np.array([[0.9], [0.436], [0.0]])
    g /= np.linalg.norm(g)
    N0 = np.linalg.svd(np.eye(3) - g @ g.T)[0][:, :2]
    N, G = block_bases(N0, g, tol=0.4)
    assert N is N0 and G is g
    N, G = block_bases(N0, g)
    np.testing.assert_allclose(np.abs(G), np.abs(g), rtol=0, atol=1e-15)
    assert np.sum(N[2] != 0) == 1 and abs(np.abs(N[2]).max() - 1.0) < 1e-15  # (the third: a group of its own)


@pytest.mark.parametrize("name, seconds", [("fullbody", 0.5), ("arm7", 2.0)])
def test_the_filter_does_not_depend_on_the_basis(monkeypatch, name, seconds):
    """The filter in the eigenvector bases and in the block bases: the same estimates and stds (β turns by an
    orthogonal matrix; the update, the prior and the drift are equivariant), to the rounding that the many
    frames' updates accumulate."""
    model = load_model(name)
    sim = simulate(model, SimOptions(duration=seconds, rate=100, seed=3))
    a = estimate(model, sim.recording).output
    monkeypatch.setattr(kf, "block_bases", lambda N, G: (N, G))
    b = estimate(model, sim.recording).output
    assert not np.array_equal(a.layout.N, b.layout.N)
    scale = np.abs(a.mean).max(0) + a.std.max(0)
    assert np.max(np.abs(a.mean - b.mean) / scale) < 1e-10  # (5e-13 here)
    np.testing.assert_allclose(a.std, b.std, rtol=1e-10, atol=0)
