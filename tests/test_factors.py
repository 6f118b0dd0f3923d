"""The measurement factors: markers held fixed against the projection factors they replace, on random rigs."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from mmtrack.config import SmootherConfig
from mmtrack.factors import MeasurementFactors
from mmtrack.geometry import se3, so3_exp
from mmtrack.observation import BodyObservation
from mmtrack.pose import StereoObservations
from mmtrack.sim.generalization import random_body, random_rig
from mmtrack.smoother import contract_to_gtsam, gtsam_to_contract
from tests.helpers import rotation_error

PIXEL_SIGMA = 0.05


def scene(seed: int):
    """A random rig and body, 0.4-2 m ahead, with noisy detections; one marker seen by the left camera only
    and one by the right only (where the body has five or more)."""
    rng = np.random.default_rng(seed)
    rig, body = random_rig(rng), random_body(rng, "b", 1)
    T = se3(so3_exp(rng.normal(0, 0.3, 3)), np.array([*rng.normal(0, 0.05, 2), rng.uniform(0.4, 2.0)]))
    points = body.markers @ T[:3, :3].T + T[:3, 3]
    left, right = rig.project(points)
    count = len(body)
    sigma_left = rng.uniform(0.5, 2.0, count) * PIXEL_SIGMA
    sigma_right = rng.uniform(0.5, 2.0, count) * PIXEL_SIGMA
    left = left + rng.normal(size=left.shape) * sigma_left[:, None]
    right = right + rng.normal(size=right.shape) * sigma_right[:, None]
    blob_left, blob_right = np.arange(count), np.arange(count)
    if count >= 5:
        left[3], blob_left[3] = np.nan, -1
        right[4], blob_right[4] = np.nan, -1
    observation = BodyObservation(body, np.arange(count), StereoObservations(body.markers, left, right, sigma_left,
                                                                             sigma_right),
                                  blob_left, blob_right, np.zeros((count, 2)), np.zeros((count, 2)), np.zeros(count))
    return rig, body, T, observation, rng


def projection_factors(rig, observation: BodyObservation) -> gtsam.NonlinearFactorGraph:
    """GTSAM's projection factor for every camera that saw each marker, on undistorted pixels."""
    graph = gtsam.NonlinearFactorGraph()
    right_in_left = gtsam.Pose3(se3(rig.R, rig.T)).inverse()
    obs = observation.observations
    for camera, uv, sigma, seen, body_P_sensor in (
            (rig.left, obs.uv_left, obs.sigma_left, observation.seen_left, None),
            (rig.right, obs.uv_right, obs.sigma_right, observation.seen_right, right_in_left)):
        calibration = gtsam.Cal3_S2(camera.K[0, 0], camera.K[1, 1], 0.0, camera.K[0, 2], camera.K[1, 2])
        for j in np.flatnonzero(seen):
            noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma[j])
            pixel = camera.undistort(uv[j:j + 1])[0]
            if body_P_sensor is None:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(pixel, noise, X(0), L(j), calibration))
            else:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(pixel, noise, X(0), L(j), calibration, body_P_sensor))
    return graph


def body_left_values(T_left_body: np.ndarray, body) -> gtsam.Values:
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3(T_left_body).inverse())
    for i, marker in enumerate(body.markers):
        values.insert(L(i), gtsam.Point3(marker))
    return values


@pytest.mark.parametrize("seed", range(6))
def test_fixed_markers_give_the_projection_factors_error_near_the_pose(seed: int) -> None:
    """Both cameras' projection factors, linearised in the marker's point, against GTSAM's own.

    The linearisation is exact to first order in the distance d from the anchor (the start's point on
    each ray): the error's relative difference is O(d / z), here d ~ 1 mm of a wrong start and z >= 0.4 m.
    """
    rig, body, T, observation, rng = scene(seed)
    factors = MeasurementFactors(rig, SmootherConfig(robust_kernel="none"))
    start = se3(so3_exp(rng.normal(0, 1e-3, 3)), rng.normal(0, 1e-3, 3)) @ T
    fixed = gtsam.NonlinearFactorGraph()
    factors.add_fixed(fixed, observation, X(0), start, np.full((len(body), 3), 2e-5))
    reference = projection_factors(rig, observation)
    depth = (body.markers @ T[:3, :3].T + T[:3, 3])[:, 2].min()
    for _ in range(5):
        pose = se3(so3_exp(rng.normal(0, 2e-3, 3)), rng.normal(0, 1e-3, 3)) @ T
        values = body_left_values(pose, body)
        expected, got = reference.error(values), fixed.error(values)
        distance = 4e-3  # m: start and pose each within ~2 mm of the truth at the markers
        assert abs(got - expected) <= 5 * distance / depth * expected + 1e-6, (got, expected)


@pytest.mark.parametrize("seed", range(3))
def test_the_consider_covariance_is_the_spread_markers_off_by_their_sigmas_give(seed: int) -> None:
    """Noise-free detections of the true markers, fitted with a file whose markers are off by their sigmas:
    the fitted poses scatter as the consider covariance says.

    Each of n = 600 draws re-solves the fixed-marker graph with GTSAM's optimiser. A sample variance of n
    draws is good to sqrt(2 / n) = 5.8 % of itself: 4 of those is the tolerance on each diagonal entry.
    """
    rig, body, T, observation, rng = scene(seed)
    points = body.markers @ T[:3, :3].T + T[:3, 3]
    left, right = rig.project(points)
    obs = observation.observations
    exact = replace(observation, observations=replace(
        obs, uv_left=np.where(np.isnan(obs.uv_left), np.nan, left), uv_right=np.where(np.isnan(obs.uv_right),
                                                                                       np.nan, right)))
    factors = MeasurementFactors(rig, SmootherConfig(robust_kernel="none"))
    marker_sigma = rng.uniform(2e-5, 2e-4, (len(body), 3))
    consider = factors.add_fixed(gtsam.NonlinearFactorGraph(), exact, X(0), T, marker_sigma)
    draws = 600
    errors = np.empty((draws, 6))
    for n in range(draws):
        wrong = body.markers + rng.normal(size=body.markers.shape) * marker_sigma
        fitted = replace(exact, observations=replace(exact.observations, model=wrong))
        graph = gtsam.NonlinearFactorGraph()
        factors.add_fixed(graph, fitted, X(0), T, marker_sigma)
        start = gtsam.Values()
        start.insert(X(0), gtsam.Pose3(T).inverse())
        estimate = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize().atPose3(X(0)).inverse().matrix()
        errors[n] = np.concatenate([estimate[:3, 3] - T[:3, 3], rotation_error(estimate[:3, :3], T[:3, :3])])
    sample = np.cov(errors.T)
    np.testing.assert_allclose(np.diag(sample), np.diag(consider), rtol=4 * np.sqrt(2 / draws))


def test_the_conversions_round_trip() -> None:
    """contract_to_gtsam and gtsam_to_contract are inverse: the test above compares through them."""
    rng = np.random.default_rng(0)
    T = se3(so3_exp(rng.normal(0, 0.5, 3)), rng.normal(0, 1, 3))
    A = rng.normal(size=(6, 6))
    covariance = A @ A.T
    pose, gtsam_covariance = contract_to_gtsam(T, covariance)
    R, t, back = gtsam_to_contract(pose, gtsam_covariance)
    np.testing.assert_allclose(back, covariance, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(se3(R, t), T, atol=1e-12)
