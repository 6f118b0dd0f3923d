"""The compiled lens model against OpenCV's, on random lenses: projection, undistortion, Jacobians."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mmtrack import camera_kernels
from mmtrack.pose import StereoObservations, project_body, residuals_and_jacobian
from mmtrack.rig import Camera, StereoRig


def random_camera(rng: np.random.Generator, terms: int) -> Camera:
    """A lens from the generalization suite's ranges (k1 -0.35..0.1 with k2, tangential; rational terms small)."""
    f = rng.uniform(250, 900)
    K = np.array([[f, 0.0, rng.uniform(300, 340)], [0.0, f * rng.uniform(0.98, 1.02), rng.uniform(220, 260)],
                  [0.0, 0.0, 1.0]])
    D = np.concatenate([[rng.uniform(-0.35, 0.1), rng.uniform(-0.05, 0.15)], rng.normal(0, 0.001, 2),
                        [rng.uniform(-0.02, 0.02)], rng.uniform(-0.02, 0.02, 3)])[:terms]
    return Camera(K, D)


def one_to_one(camera: Camera, xy: np.ndarray) -> np.ndarray:
    """Whether the lens maps the ray to each normalised point one-to-one: image radius rising all the way out.

    Past its fold a strong barrel lens sends two rays to one pixel and no
    undistortion can tell them apart; no real image contains such pixels.
    """
    fractions = np.linspace(0.0, 1.0, 100)[1:]
    out = np.empty(len(xy), bool)
    for i, point in enumerate(xy):
        uv = camera.project(np.column_stack([np.outer(fractions, point), np.ones(len(fractions))]))
        out[i] = np.all(np.diff(np.linalg.norm(uv - camera.K[:2, 2], axis=1)) > 0)
    return out


def points_in_view(camera: Camera, rng: np.random.Generator, count: int) -> np.ndarray:
    """Camera-frame points inside the half-angle a 640x480 image of this lens covers, where it is one-to-one."""
    half_width = 320 / camera.K[0, 0]
    xy = rng.uniform(-half_width, half_width, (4 * count, 2)) * np.array([1.0, 0.75])
    xy = xy[one_to_one(camera, xy)][:count]
    return np.column_stack([xy, np.ones(len(xy))]) * rng.uniform(0.3, 8.0, (len(xy), 1))


@pytest.mark.parametrize("terms", [4, 5, 8])
def test_projection_matches_opencv(terms: int) -> None:
    rng = np.random.default_rng(terms)
    for _ in range(20):
        camera = random_camera(rng, terms)
        points = points_in_view(camera, rng, 50)
        expected = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.K, camera.D)[0].reshape(-1, 2)
        np.testing.assert_allclose(camera.project(points), expected, atol=1e-9)


@pytest.mark.parametrize("terms", [5, 8])
def test_undistortion_inverts_the_projection(terms: int) -> None:
    rng = np.random.default_rng(10 + terms)
    for _ in range(20):
        camera = random_camera(rng, terms)
        points = points_in_view(camera, rng, 50)
        xy = camera.normalize(camera.project(points))
        np.testing.assert_allclose(xy, points[:, :2] / points[:, 2:], atol=1e-9)


def test_a_pixel_past_the_lens_fold_keeps_its_best_point() -> None:
    """Beyond where a strong barrel lens stops being one-to-one there is no inverse: no NaN, no divergence."""
    camera = Camera(np.array([[428.0, 0, 640], [0, 430, 400], [0, 0, 1]]), np.array([-0.3, 0.1, 0.001, -0.002, -0.02]))
    corners = np.array([[0.0, 0.0], [1279.0, 799.0], [0.0, 799.0]])
    xy = camera.normalize(corners)
    assert np.all(np.isfinite(xy)) and np.abs(xy).max() < 10


def test_pose_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(3)
    left, right = random_camera(rng, 5), random_camera(rng, 8)
    rig = StereoRig((640, 480), left, right, cv2.Rodrigues(np.array([0.01, 0.03, -0.02]))[0],
                    np.array([-0.1, 0.002, 0.003]))
    model = rng.normal(0, 0.05, (5, 3))
    R, t = cv2.Rodrigues(np.array([0.2, -0.3, 0.1]))[0], np.array([0.05, -0.02, 1.2])
    analytic = project_body(rig, model, R, t)
    step = 1e-7
    for k in range(6):
        delta = np.zeros(6)
        delta[k] = step
        moved = project_body(rig, model, cv2.Rodrigues(delta[3:])[0] @ R, t + delta[:3])
        for side in ("left", "right"):
            numeric = (moved[side][0] - analytic[side][0]) / step
            np.testing.assert_allclose(analytic[side][1][:, :, k], numeric, atol=2e-3 * np.abs(numeric).max() + 1e-6)


def test_stereo_residuals_skip_missed_detections() -> None:
    rng = np.random.default_rng(4)
    rig = StereoRig((640, 480), random_camera(rng, 5), random_camera(rng, 5), np.eye(3), np.array([-0.1, 0.0, 0.0]))
    model = rng.normal(0, 0.05, (4, 3))
    R, t = np.eye(3), np.array([0.0, 0.0, 1.5])
    uv_left, uv_right = rig.project(model @ R.T + t)
    uv_left[1] = np.nan
    sigma = np.full(4, 0.05)
    r, J = residuals_and_jacobian(rig, StereoObservations(model, uv_left + 0.05, uv_right, sigma, sigma), R, t)
    assert r.shape == (14,) and J.shape == (14, 6)
    np.testing.assert_allclose(r[:6], 1.0, atol=1e-9)  # the three left detections, one sigma off in u and v
    np.testing.assert_allclose(r[6:], 0.0, atol=1e-9)


def test_models_the_kernels_lack_stay_with_opencv() -> None:
    assert camera_kernels.padded_coefficients(np.zeros(12)) is None
    camera = Camera(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.r_[-0.2, 0.05, 0, 0, 0, 0, 0, 0, 0.001,
                                                                               0, 0.001, 0])
    points = points_in_view(camera, np.random.default_rng(5), 10)
    expected = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.K, camera.D)[0].reshape(-1, 2)
    np.testing.assert_allclose(camera.project(points), expected, atol=1e-9)


def without_kernels(rig: StereoRig) -> StereoRig:
    """The same rig on OpenCV's and numpy's code paths (the kernels' cached coefficients hidden)."""
    plain = StereoRig(rig.image_size, Camera(rig.left.K, rig.left.D), Camera(rig.right.K, rig.right.D), rig.R, rig.T)
    for camera in (plain.left, plain.right):
        camera.__dict__["kernel_coefficients"] = None
    return plain


def test_compiled_gauss_newton_agrees_with_numpy() -> None:
    from mmtrack.pose import fitted_start, gauss_newton

    rng = np.random.default_rng(6)
    for trial in range(20):
        rig = StereoRig((640, 480), random_camera(rng, 5), random_camera(rng, 8),
                        cv2.Rodrigues(rng.normal(0, 0.02, 3))[0], np.array([-rng.uniform(0.05, 0.15), 0.0, 0.0]))
        model = rng.normal(0, 0.05, (5, 3))
        R, t = cv2.Rodrigues(rng.normal(0, 0.5, 3))[0], np.array([0.0, 0.0, rng.uniform(0.5, 3.0)])
        uv_left, uv_right = rig.project(model @ R.T + t)
        sigma = rng.uniform(0.01, 0.1, 5)
        uv_left, uv_right = uv_left + rng.normal(0, 1, uv_left.shape) * sigma[:, None], uv_right + 0.05
        if trial % 3 == 0:
            uv_right[2] = np.nan
        obs = StereoObservations(model, uv_left, uv_right, sigma, np.full(5, 0.05))
        R0, t0 = cv2.Rodrigues(rng.normal(0, 0.03, 3))[0] @ R, t + rng.normal(0, 0.01, 3)
        compiled, reference = gauss_newton(rig, obs, R0, t0), gauss_newton(without_kernels(rig), obs, R0, t0)
        np.testing.assert_allclose(compiled.R, reference.R, atol=1e-9)
        np.testing.assert_allclose(compiled.t, reference.t, atol=1e-9)
        np.testing.assert_allclose(compiled.covariance, reference.covariance, rtol=1e-6,
                                   atol=1e-9 * np.abs(reference.covariance).max())
        assert compiled.dof == reference.dof
        np.testing.assert_allclose([compiled.chi2, compiled.reprojection_rms],
                                   [reference.chi2, reference.reprojection_rms], rtol=1e-6)
        # a smoother's start: the same fit (reweighted on the compiled path) and the largest whitened residual at it
        for start_rig in (rig, without_kernels(rig)):
            fit = gauss_newton(start_rig, obs, R0, t0, 5, 3.0)
            residuals, _ = residuals_and_jacobian(start_rig, obs, fit.R, fit.t)
            R_start, t_start, largest = fitted_start(start_rig, obs, R0, t0, 5, 3.0)
            np.testing.assert_allclose(R_start, fit.R, atol=1e-9)
            np.testing.assert_allclose(t_start, fit.t, atol=1e-9)
            assert largest == pytest.approx(np.abs(residuals).max(), rel=1e-6)


def blobs_at(uv: np.ndarray):
    from mmtrack.detect import Blobs

    n = len(uv)
    return Blobs(uv, np.full(n, 3.0), np.full(n, 20.0), np.full(n, 100.0), np.full(n, 900.0), np.full(n, 0.03))


def test_compiled_marker_images_agree_with_the_step_by_step_prediction() -> None:
    """One call for association's corrections and predicted detections: the same as the stages it fuses
    (OpenCV and numpy on the same rig), on generated rigs and bodies, with and without a learned row offset."""
    from mmtrack.associate import predicted_pixels
    from mmtrack.geometry import so3_exp
    from mmtrack.match import LinearRowOffset
    from mmtrack.observation import compiled_marker_images, marker_corrections, observe
    from mmtrack.sim.generalization import random_body, random_rig

    rng = np.random.default_rng(21)
    checked = 0
    for _ in range(12):
        rig = random_rig(rng)
        plain_rig = without_kernels(rig)
        body = random_body(rng, "b", 1)
        width, height = rig.image_size
        for _ in range(10):
            R = so3_exp(rng.normal(0, 0.6, 3))
            t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.4, 4.0)])
            learned = LinearRowOffset(rng.normal(0, 2.0, 4), float(width), float(height))
            for row_offset in (None, learned):
                compiled = compiled_marker_images(rig, body, R, t, row_offset)
                assert compiled is not None
                corrections, (left, right) = compiled
                # a plain callable: the step-by-step path, as for a row-offset model of some other kind
                step_model = None if row_offset is None else (lambda a, d, m=row_offset: m(a, d))
                assert compiled_marker_images(plain_rig, body, R, t, step_model) is None
                expected = marker_corrections(plain_rig, body, R, t, step_model)
                predicted = predicted_pixels(plain_rig, body, R, t, expected)
                for got, want in ((corrections.shift_left, expected.shift_left),
                                  (corrections.shift_right, expected.shift_right),
                                  (corrections.row_offset, expected.row_offset)):
                    np.testing.assert_allclose(got, want, atol=1e-7)
                for got, want in ((left, predicted["left"]), (right, predicted["right"])):
                    inside = want[2]
                    np.testing.assert_array_equal(got[2], inside)
                    np.testing.assert_allclose(got[0][inside], want[0][inside], atol=1e-7)
                    np.testing.assert_allclose(got[1][inside], want[1][inside], atol=1e-7 * np.abs(want[1]).max())
                    checked += int(inside.sum())
                # and back: the detections where predicted, their centres with the shifts and row offset removed
                detected_left, detected_right = blobs_at(left[0]), blobs_at(right[0])
                markers = np.arange(len(body))
                observation = observe(rig, body, markers, detected_left, detected_right, markers, markers,
                                      corrections, lambda s: np.asarray(s), "predicted")
                centres, step_centres = observation.centres(rig), observation.centres(plain_rig)
                projected_left, projected_right = plain_rig.project(body.markers @ R.T + t)
                np.testing.assert_allclose(centres.uv_left, projected_left, atol=1e-7)
                np.testing.assert_allclose(centres.uv_right, step_centres.uv_right, atol=1e-9)
                np.testing.assert_allclose(centres.uv_right, projected_right, atol=1e-7)
    assert checked > 300
