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
