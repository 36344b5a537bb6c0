"""Voxel maps: statistics against a plain reference computation, keys, local planes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubewatch.compare.voxel import build_voxel_map, fit_planes, pack_keys, unpack_keys


def test_counts_means_and_covariances_match_a_plain_computation() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.0, 1.0, (5000, 3)) + np.array([1200.0, -3.0, 2.0])
    size = 0.2
    vmap = build_voxel_map(pts, size, with_covariance=True)
    coords = np.floor(pts / size).astype(np.int64)
    for k in rng.choice(len(vmap), 25, replace=False):
        own = np.all(coords == vmap.coords[k], axis=1)
        assert vmap.counts[k] == own.sum()
        np.testing.assert_allclose(vmap.means[k], pts[own].mean(axis=0), atol=1e-9)
        if own.sum() > 1:
            np.testing.assert_allclose(
                vmap.covariances[k], np.cov(pts[own].T, bias=True), atol=1e-9
            )
    assert vmap.counts.sum() == len(pts)
    np.testing.assert_array_equal(np.all(coords == vmap.coords[vmap.point_voxel], axis=1), True)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(*[st.integers(-(2**20), 2**20 - 1)] * 3), min_size=1, max_size=50))
def test_keys_round_trip(coords: list[tuple[int, int, int]]) -> None:
    c = np.array(coords, dtype=np.int64)
    np.testing.assert_array_equal(unpack_keys(pack_keys(c)), c)


def test_keys_refuse_clouds_beyond_their_range() -> None:
    with pytest.raises(ValueError, match="beyond"):
        pack_keys(np.array([[2**21, 0, 0]], dtype=np.int64))


@pytest.mark.parametrize("pooled", [True, False])
def test_a_noisy_plane_gives_its_normal_and_noise(pooled: bool) -> None:
    rng = np.random.default_rng(1)
    normal = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-1, 1, (2, 40_000))
    pts = a[:, None] * u + b[:, None] * v + rng.normal(0.0, 0.004, 40_000)[:, None] * normal
    vmap = build_voxel_map(pts, 0.1, with_covariance=True)
    planes = fit_planes(vmap, min_points=10, pooled=pooled)
    full = planes.well_defined & (vmap.counts > 100)
    cos = np.abs(planes.normals[full] @ normal)
    assert np.median(cos) > 0.999
    assert np.median(planes.sigma_m[full]) == pytest.approx(0.004, rel=0.25)
