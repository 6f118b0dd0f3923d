from __future__ import annotations

import numpy as np
import pytest

from mmtrack.pipeline import FramePipeline
from mmtrack.pose import StereoObservations, gauss_newton, kabsch, mirrored_start, residuals_and_jacobian
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import PLATE_MARKERS, get_scenario, paper_rig
from mmtrack.tracker import estimate_from_pose
from tests.helpers import nearest_errors, rotation_error, true_image_centres

RIG = paper_rig()


def cramer_rao_bound(body, T, sigma_px: float) -> np.ndarray:
    """(6, 6) CRB of the pose from both cameras' views of every marker with iid pixel noise sigma."""
    left, right = true_image_centres(RIG, body, T)
    n = len(body.markers)
    obs = StereoObservations(body.markers, left, right, np.full(n, sigma_px), np.full(n, sigma_px))
    _, J = residuals_and_jacobian(RIG, obs, T[:3, :3], T[:3, 3])
    return np.linalg.inv(J.T @ J)


# The bound holds for unbiased estimates. A static trial shows each disc at one sub-pixel position for
# all its frames, and a centroid of an undersampled blob carries a position-dependent error ("pixel
# locking": ~0.02 px for the saturated discs at 0.9 m, ~0.03 px for the 3.8 px discs at 2.23 m). Such
# a trial is one draw of that error, not an average over it, so it is checked where read noise
# dominates: 1.34 and 1.78 m. `mmtrack bench --crb` prints the ratio for every static trial.
@pytest.mark.parametrize("name", [f"static-d{d}-a{a}" for d in ("1.34", "1.78") for a in ("+0.00", "+0.17", "-0.34")])
def test_per_frame_pose_reaches_the_cramer_rao_bound(name: str) -> None:
    scenario = get_scenario(name)
    body = scenario.bodies[0]
    pipeline = FramePipeline(RIG, scenario.bodies)
    pose_errors, pixel_errors = [], []
    T = None
    for frame in render_frames(scenario, RIG, seed=11):
        T = frame.truth[body.name]
        measurement = pipeline.process(frame.left, frame.right, frame.t)
        observation = measurement.body(body.name)
        assert observation is not None
        pose_errors.append(np.concatenate([observation.fit.t - T[:3, 3], rotation_error(observation.fit.R, T[:3, :3])]))
        left, right = true_image_centres(RIG, body, T)
        pixel_errors += [nearest_errors(measurement.blobs_left.uv, left),
                         nearest_errors(measurement.blobs_right.uv, right)]
    sigma_px = float(np.sqrt(np.mean(np.vstack(pixel_errors) ** 2)))
    bound = np.sqrt(np.diag(cramer_rao_bound(body, T, sigma_px)))
    rms = np.sqrt(np.mean(np.array(pose_errors) ** 2, axis=0))
    print(f"{name}: sigma {sigma_px:.4f} px; RMS/CRB per axis {np.round(rms / bound, 2)}")
    assert np.all(rms <= 1.5 * bound)


def test_gauss_newton_converges_from_kabsch_to_the_truth() -> None:
    R_true = np.array([[0.96, 0.0, 0.28], [0.0, 1.0, 0.0], [-0.28, 0.0, 0.96]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_true, [0.05, 0.02, 1.1]
    from mmtrack.bodies import BodyModel

    body = BodyModel("plate", 1, PLATE_MARKERS, 0.03)
    left, right = true_image_centres(RIG, body, T)
    obs = StereoObservations(body.markers, left, right, np.full(3, 0.05), np.full(3, 0.05))
    noisy = body.markers @ R_true.T + T[:3, 3] + np.random.default_rng(1).normal(0, 0.003, (3, 3))
    R0, t0 = kabsch(body.markers, noisy)
    fit = gauss_newton(RIG, obs, R0, t0)
    assert np.linalg.norm(fit.t - T[:3, 3]) < 2e-4  # only the disc-centroid offsets remain
    assert fit.dof == 6


def test_mirrored_start_reflects_the_normal_about_the_line_of_sight() -> None:
    R = np.array([[0.94, 0.0, 0.34], [0.0, 1.0, 0.0], [-0.34, 0.0, 0.94]])
    R = np.linalg.svd(R)[0] @ np.linalg.svd(R)[2]
    t = np.array([0.3, -0.1, 2.0])
    R_m, t_m = mirrored_start(PLATE_MARKERS, R, t)
    centre = R @ PLATE_MARKERS.mean(axis=0) + t
    np.testing.assert_allclose(R_m @ PLATE_MARKERS.mean(axis=0) + t_m, centre, atol=1e-12)
    sight = centre / np.linalg.norm(centre)
    normal, mirrored = R[:, 2], R_m[:, 2]
    assert abs(normal @ sight - mirrored @ sight) < 1e-9  # same angle to the line of sight...
    assert np.linalg.norm(np.cross(sight, normal) + np.cross(sight, mirrored)) < 1e-9  # ...on the other side


def test_gtsam_covariance_convention() -> None:
    """The body-frame, rotation-first covariance is the same uncertainty, mapped by the adjoint."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    covariance = A @ A.T * 1e-6
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)
    estimate = estimate_from_pose("b", 0.0, R, [0.1, 0.2, 1.0], covariance, True, np.arange(3), "frame")
    body_cov = estimate.covariance_gtsam()
    np.testing.assert_allclose(body_cov[:3, :3], R.T @ covariance[3:, 3:] @ R, atol=1e-15)
    np.testing.assert_allclose(body_cov[3:, 3:], R.T @ covariance[:3, :3] @ R, atol=1e-15)
