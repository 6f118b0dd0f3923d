"""Association of detections with a predicted body."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from mmtrack.associate import associate
from mmtrack.bodies import BodyModel
from mmtrack.detect import Blobs
from tests.conftest import make_rig
from tests.helpers import true_image_centres

RIG = make_rig()
BODY = BodyModel("w", 1, np.array([[0, 0, 0], [0.11, 0, 0], [0.03, 0.09, 0], [0.15, 0.06, 0]], float), 0.02)
GATE = float(chi2.ppf(0.9999, 2))
SIGMA = 0.03


def blobs(uv: np.ndarray) -> Blobs:
    n = len(uv)
    return Blobs(np.asarray(uv, float), np.full(n, 2.0), np.full(n, 10.0), np.full(n, 80.0), np.full(n, 400.0),
                 np.full(n, SIGMA))


def truth() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [0.05, -0.03, 1.4]
    return T


def run(detections_left, detections_right, covariance, shift=(0.0, 0.0, 0.0)):
    T = truth()
    bl, br = blobs(detections_left), blobs(detections_right)
    return associate(RIG, BODY, T[:3, :3], T[:3, 3] + np.asarray(shift), covariance, bl, br, np.ones(len(bl), bool),
                     np.ones(len(br), bool), lambda s: np.asarray(s), GATE)


def test_every_marker_finds_its_detection_among_glints_and_in_any_order() -> None:
    left, right = true_image_centres(RIG, BODY, truth())
    glint = left[0] + [6.0, -4.0]
    order = [2, 0, 3, 1]
    association = run(np.vstack([left[order], [glint]]), right[::-1], np.eye(6) * 1e-8)
    assert association.blob_left.tolist() == [1, 3, 0, 2]
    assert association.blob_right.tolist() == [3, 2, 1, 0]
    assert association.truncated_chi2(GATE) < 4 * 2 * 2 * 3  # eight near-exact pairings


def test_a_marker_one_camera_misses_is_still_claimed_in_the_other() -> None:
    left, right = true_image_centres(RIG, BODY, truth())
    association = run(left, right[1:], np.eye(6) * 1e-8)
    assert association.blob_left.tolist() == [0, 1, 2, 3]
    assert association.blob_right.tolist() == [-1, 0, 1, 2]


def test_the_gate_widens_with_the_prediction_uncertainty() -> None:
    """The prediction 3 mm off: outside a certain prediction's gate, inside an uncertain one's."""
    left, right = true_image_centres(RIG, BODY, truth())
    shift = (0.003, 0.0, 0.0)  # ~0.6 px at 1.4 m: 20 detection sigmas
    certain = run(left, right, np.eye(6) * 1e-10, shift)
    uncertain = run(left, right, np.diag([0.003**2] * 3 + [1e-6] * 3), shift)
    assert (certain.blob_left < 0).all()
    assert (uncertain.blob_left >= 0).all()


def test_where_the_gate_leaves_a_choice_the_assignment_is_global() -> None:
    """Two markers 1 px apart, two detections in both their gates: the nearest detection for the first marker
    (0.55 px) would leave the second 1.6 px from its only one; the one-to-one optimum pairs them crosswise."""
    from mmtrack.associate import _assign

    predicted = np.array([[100.0, 100.0], [101.0, 100.0]])
    detections = blobs(np.array([[100.55, 100.0], [99.4, 100.0], [300.0, 300.0]]))
    sigmas = np.ones(3)  # the pose certain: d^2 is the squared distance in pixels
    blob, distance = _assign(predicted, np.zeros((2, 2, 6)), np.ones(2, bool), np.zeros((6, 6)), detections,
                             np.ones(3, bool), sigmas, 10.0)
    assert blob.tolist() == [1, 0]
    np.testing.assert_allclose(distance, [0.36, 0.2025])
    # a detection already claimed by another body is not offered
    blob, _ = _assign(predicted, np.zeros((2, 2, 6)), np.ones(2, bool), np.zeros((6, 6)), detections,
                      np.array([True, False, True]), sigmas, 10.0)
    assert blob.tolist() == [-1, 0]  # to the marker it is nearer


def test_the_compiled_follow_path_gives_the_general_paths_numbers_bit_for_bit() -> None:
    """Random rigs (strong lenses), bodies (discs and spheres, some with marker sigmas), poses, prediction errors
    and uncertainties, learned row offsets, sigma settings, glints, misses and claimed detections: where the gate
    leaves no choice the one compiled call returns exactly what associate, associated_observation, the centres
    and their residuals return (tracking and identification both use it); where it leaves one it declines, and
    the general path's assignment decides."""
    from dataclasses import replace

    from mmtrack.associate import _compiled_frame, associate_and_observe, associated_observation
    from mmtrack.config import SmootherConfig
    from mmtrack.geometry import se3, so3_exp
    from mmtrack.match import LinearRowOffset
    from mmtrack.pose import residuals_and_jacobian
    from mmtrack.sim.generalization import random_body, random_rig

    rng = np.random.default_rng(41)
    compared = declined = 0
    for _ in range(60):
        rig = random_rig(rng)
        body = random_body(rng, "b", 1)
        if rng.random() < 0.3:
            body = replace(body, marker_sigma=rng.uniform(1e-4, 1e-3, (len(body), 3)))
        width, height = rig.image_size
        T = se3(so3_exp(rng.normal(0.0, 0.4, 3)) @ np.diag([1.0, -1.0, -1.0]),
                np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 2.0)]))
        left, right = true_image_centres(rig, body, T)
        sigma = rng.uniform(0.01, 0.2)
        glints = rng.uniform([0, 0], [width, height], (int(rng.integers(0, 4)), 2))
        keep_left, keep_right = rng.random(len(left)) > 0.15, rng.random(len(right)) > 0.15
        detections_left = np.vstack([left[keep_left] + rng.normal(0, sigma, (keep_left.sum(), 2)), glints])
        detections_right = np.vstack([right[keep_right] + rng.normal(0, sigma, (keep_right.sum(), 2)), glints[:1]])
        blobs_left, blobs_right = blobs(detections_left), blobs(detections_right)
        free_left, free_right = rng.random(len(blobs_left)) > 0.1, rng.random(len(blobs_right)) > 0.1
        covariance = np.diag(np.concatenate([np.full(3, rng.uniform(1e-4, 3e-3)) ** 2,
                                             np.full(3, rng.uniform(1e-3, 2e-2)) ** 2]))
        predicted = se3(so3_exp(rng.normal(0.0, 0.003, 3)), rng.normal(0.0, 0.002, 3)) @ T
        R, t = predicted[:3, :3], predicted[:3, 3]
        row_offset = None if rng.random() < 0.3 else LinearRowOffset(rng.normal(0.0, 0.3, 4), float(width),
                                                                     float(height))
        scale, floor = (1.0, 0.0) if rng.random() < 0.5 else (rng.uniform(0.8, 2.0), rng.uniform(0.0, 0.5))

        fast = _compiled_frame(rig, body, R, t, covariance, blobs_left, blobs_right, free_left, free_right, scale,
                               floor, GATE, row_offset, 3, "predicted", True)
        # a followed body's call, without the association: the same observation, residuals and count
        lean = _compiled_frame(rig, body, R, t, covariance, blobs_left, blobs_right, free_left, free_right, scale,
                               floor, GATE, row_offset, 3, "predicted", True, with_association=False)
        assert (lean is None) == (fast is None)
        if fast is not None and lean is not None:
            assert lean.association is None and lean.claimed == fast.claimed == fast.association.count
            assert lean.enough == fast.enough
            assert lean.innovation == fast.innovation and lean.largest_residual == fast.largest_residual
            if len(fast.residuals):
                from mmtrack.associate import innovation_chi2

                assert fast.innovation == innovation_chi2(fast.residuals, fast.jacobian, covariance)
                assert fast.largest_residual == np.abs(fast.residuals).max()
            else:
                assert fast.innovation == fast.largest_residual == np.inf
            assert np.array_equal(lean.residuals, fast.residuals) and np.array_equal(lean.jacobian, fast.jacobian)
            assert (lean.observation is None) == (fast.observation is None)
            if fast.observation is not None and lean.observation is not None:
                for field in ("marker_index", "blob_left", "blob_right", "shift_left", "shift_right", "row_offset"):
                    assert np.array_equal(getattr(lean.observation, field), getattr(fast.observation, field)), field
                for field in ("model", "uv_left", "uv_right", "sigma_left", "sigma_right"):
                    for ours_o, theirs_o in ((lean.observation.observations, fast.observation.observations),
                                             (lean.observation.centres(rig), fast.observation.centres(rig))):
                        assert np.array_equal(getattr(ours_o, field), getattr(theirs_o, field), equal_nan=True)
        association = associate(rig, body, R, t, covariance, blobs_left, blobs_right, free_left, free_right,
                                lambda s, scale=scale, floor=floor: np.hypot(np.asarray(s) * scale, floor), GATE,
                                row_offset)
        if fast is None:
            declined += 1
            settings = SmootherConfig(pixel_sigma_scale=scale, pixel_sigma_floor=floor)
            frame = associate_and_observe(rig, body, R, t, covariance, blobs_left, blobs_right, free_left, free_right,
                                          settings, GATE, row_offset, 3, "predicted")
            assert np.array_equal(frame.association.blob_left, association.blob_left)
            assert np.array_equal(frame.association.blob_right, association.blob_right)
            continue
        compared += 1
        for field in ("blob_left", "blob_right", "distance_left", "distance_right", "in_view_left",
                      "in_view_right"):
            assert np.array_equal(getattr(fast.association, field), getattr(association, field)), field
        for field in ("shift_left", "shift_right", "row_offset", "model_sigma_px"):
            ours_c, theirs_c = getattr(fast.association.corrections, field), getattr(association.corrections, field)
            assert (ours_c is None and theirs_c is None) or np.array_equal(ours_c, theirs_c), field
        seen = (association.blob_left >= 0) | (association.blob_right >= 0)
        assert fast.enough == (seen.sum() >= 3 and association.count >= 4)
        if not seen.any():
            assert fast.observation is None
            continue
        general = associated_observation(rig, body, association, blobs_left, blobs_right,
                                         lambda s, scale=scale, floor=floor: np.hypot(np.asarray(s) * scale, floor),
                                         "predicted")
        ours = fast.observation
        assert ours is not None
        for field in ("marker_index", "blob_left", "blob_right", "shift_left", "shift_right", "row_offset"):
            assert np.array_equal(getattr(ours, field), getattr(general, field)), field
        for field in ("model", "uv_left", "uv_right", "sigma_left", "sigma_right"):
            assert np.array_equal(getattr(ours.observations, field), getattr(general.observations, field),
                                  equal_nan=True), field
            assert np.array_equal(getattr(ours.centres(rig), field), getattr(general.centres(rig), field),
                                  equal_nan=True), field
        if fast.enough:
            residuals, jacobian = residuals_and_jacobian(rig, general.centres(rig), R, t)
            assert np.array_equal(fast.residuals, residuals) and np.array_equal(fast.jacobian, jacobian)
        else:
            assert len(fast.residuals) == 0
    assert compared >= 40 and declined <= 20, (compared, declined)


def test_an_observation_s_centres_take_off_the_row_offset_then_the_shift() -> None:
    """The compiled centres are numpy's steps to the bit: the right camera's learned row offset moved off its
    seen detections along their rectified row, then each camera's centroid shift subtracted."""
    from mmtrack.observation import BodyObservation
    from mmtrack.pose import StereoObservations

    rng = np.random.default_rng(8)
    for _ in range(50):
        k = int(rng.integers(3, 8))
        uv_left, uv_right = rng.uniform([50, 50], [590, 430], (k, 2)), rng.uniform([50, 50], [590, 430], (k, 2))
        seen_left, seen_right = rng.random(k) < 0.8, rng.random(k) < 0.8
        uv_left[~seen_left], uv_right[~seen_right] = np.nan, np.nan
        shift_left, shift_right = rng.normal(0, 0.05, (k, 2)), rng.normal(0, 0.05, (k, 2))
        row_offset = rng.normal(0, 0.5, k) * (rng.random() < 0.7)
        observation = BodyObservation(None, np.arange(k), StereoObservations(np.zeros((k, 3)), uv_left, uv_right,
                                                                              np.ones(k), np.ones(k)),
                                      np.where(seen_left, np.arange(k), -1), np.where(seen_right, np.arange(k), -1),
                                      shift_left, shift_right, row_offset)
        centres = observation.centres(RIG)
        expected_right = uv_right.copy()
        if seen_right.any() and np.abs(row_offset[seen_right]).max() > 1e-6:
            expected_right[seen_right] = RIG.shift_rectified_rows(uv_right[seen_right], row_offset[seen_right],
                                                                  "right")
            # the offset moves the detection along its rectified row only (where the lens model inverts well)
            central = seen_right & (np.abs(uv_right - [320, 240]) < [200, 150]).all(axis=1)
            moved = RIG.rectify_points(expected_right[central], "right") - RIG.rectify_points(uv_right[central],
                                                                                               "right")
            assert np.allclose(moved[:, 1], row_offset[central], atol=1e-6)
            assert np.allclose(moved[:, 0], 0.0, atol=1e-6)
        assert np.array_equal(centres.uv_left, uv_left - shift_left, equal_nan=True)
        assert np.array_equal(centres.uv_right, expected_right - shift_right, equal_nan=True)
