"""Triangulation on random rigs: exact on exact pixels, and a covariance that matches its scatter on noisy ones."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from mmtrack.triangulate import point_covariance, triangulate_pixels
from tests.conftest import make_rig

RNG = np.random.default_rng(31)


def _points(count: int) -> np.ndarray:
    depth = RNG.uniform(0.5, 3.0, count)
    return np.column_stack([RNG.uniform(-0.4, 0.4, count) * depth, RNG.uniform(-0.3, 0.3, count) * depth, depth])


def test_exact_pixels_give_the_points_back() -> None:
    for distortion in (False, True):
        rig = make_rig(distortion=distortion)
        points = _points(50)
        uv_left, uv_right = rig.project(points)
        found, error = triangulate_pixels(rig, uv_left, uv_right)
        assert np.abs(found - points).max() < 1e-6 * points[:, 2].max() and error.max() < 1e-6


def test_the_covariance_is_the_scatter_of_noisy_triangulations() -> None:
    """Pixels with sigma 0.2 px, points at 0.5-1.5 m: the squared Mahalanobis error of each point is chi-square
    with 3 dof, so its mean over N points lies within 5 sqrt(6 / N) of 3, plus the 10 % that point_covariance's
    own first-order model (rectified pixels at the raw pixels' scale) allows; measured 3.15-3.27 here, and the
    pixel-space ML point scatters the same, so it is the model, not the triangulation."""
    rig = make_rig(distortion=False)
    depth = RNG.uniform(0.5, 1.5, 2000)
    points = np.column_stack([RNG.uniform(-0.4, 0.4, 2000) * depth, RNG.uniform(-0.3, 0.3, 2000) * depth, depth])
    uv_left, uv_right = rig.project(points)
    sigma = np.full(len(points), 0.2)
    noisy_left = uv_left + RNG.normal(0, 0.2, uv_left.shape)
    noisy_right = uv_right + RNG.normal(0, 0.2, uv_right.shape)
    found, _ = triangulate_pixels(rig, noisy_left, noisy_right)
    covariance = point_covariance(rig, found, sigma, sigma)
    errors = found - points
    mahalanobis = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(covariance), errors)
    assert abs(mahalanobis.mean() - 3.0) <= 0.3 + 5 * np.sqrt(6 / len(points))
    assert np.mean(mahalanobis > chi2.ppf(0.99, 3)) < 0.02  # no heavy tail the first-order covariance misses


def test_the_compiled_stage_gives_the_general_path_s_points() -> None:
    """``triangulate_matches`` in one compiled call against its numpy path (a lens model the kernels lack takes
    that one), on random rigs: pairs behind a camera or past the reprojection gate dropped alike, learned row
    offsets taken off alike, the same points, errors and covariances (to the last bits, where BLAS and plain
    loops sum the 3x3 products in another order)."""
    from dataclasses import replace

    from mmtrack.match import StereoMatches
    from mmtrack.sim.generalization import random_rig
    from mmtrack.triangulate import triangulate_matches

    rng = np.random.default_rng(5)
    for _ in range(30):
        rig = random_rig(rng)
        assert rig.kernel_stereo is not None
        count = 12
        depth = rng.uniform(0.4, 4.0, count)
        points = np.column_stack([rng.uniform(-0.3, 0.3, count) * depth, rng.uniform(-0.2, 0.2, count) * depth,
                                  depth])
        uv_left, uv_right = rig.project(points)
        uv_right = uv_right + rng.normal(0, 0.3, uv_right.shape)
        uv_right[:3, 1] += rng.uniform(5, 40, 3)  # wrong pairs: far off their epipolar lines
        offsets = rng.choice([0.0, 1.0], count) * rng.normal(0, 0.5, count)
        matches = StereoMatches(uv_left, uv_right, np.arange(count), np.arange(count)[::-1].copy(),
                                rng.uniform(2, 6, count), np.zeros(count), np.zeros(0, int), np.zeros(0, int),
                                epipolar_offset=offsets)
        sigma_left, sigma_right = rng.uniform(0.01, 0.3, count), rng.uniform(0.01, 0.3, count)
        general = replace(rig)
        general.__dict__["kernel_stereo"] = None  # the cached property, as for a lens the kernels lack
        compiled = triangulate_matches(rig, matches, 2.0, sigma_left, sigma_right)
        expected = triangulate_matches(general, matches, 2.0, sigma_left, sigma_right)
        assert 0 < len(expected) < count
        for field in ("left_index", "right_index", "uv_left", "uv_right", "radius_px", "row_offset"):
            np.testing.assert_array_equal(getattr(compiled, field), getattr(expected, field))
        np.testing.assert_allclose(compiled.points, expected.points, rtol=1e-12, atol=0)
        np.testing.assert_allclose(compiled.reprojection_error, expected.reprojection_error, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(compiled.covariance, expected.covariance, rtol=1e-9,
                                   atol=1e-12 * np.abs(expected.covariance).max())
