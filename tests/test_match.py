from __future__ import annotations

import cv2
import numpy as np

from mmtrack.detect import Blobs, detect
from mmtrack.match import (
    NOT_A_PAIR,
    EpipolarMatcher,
    LinearRowOffset,
    MatcherConfig,
    _gated_costs,
    _median,
    match_epipolar,
    match_paper,
    relative_geometry,
)
from mmtrack.rig import StereoRig
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import get_scenario, paper_rig
from mmtrack.triangulate import triangulate_matches
from tests.helpers import true_image_centres

RIG = paper_rig()


def blobs(uv) -> Blobs:
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    n = len(uv)
    return Blobs(uv, np.full(n, 3.0), np.full(n, 20.0), np.full(n, 100.0), np.full(n, 1000.0), np.full(n, 0.05))


def true_pairs(frame, body, blobs_left: Blobs, blobs_right: Blobs) -> set[tuple[int, int]]:
    left, right = true_image_centres(RIG, body, frame.truth[body.name])
    li = [int(np.argmin(np.linalg.norm(blobs_left.uv - p, axis=1))) for p in left]
    ri = [int(np.argmin(np.linalg.norm(blobs_right.uv - p, axis=1))) for p in right]
    return set(zip(li, ri, strict=True))


# --- Algorithm 1 -------------------------------------------------------------
def test_relative_geometry_sorts_offsets_by_length() -> None:
    geometry = relative_geometry(np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 10.0]]))
    np.testing.assert_allclose(geometry[0], [[0.0, 10.0], [30.0, 0.0]])


def test_algorithm1_matches_shifted_views() -> None:
    left = np.array([[100.0, 100.0], [180.0, 110.0], [130.0, 190.0], [250.0, 160.0]])
    right = left[[2, 0, 3, 1]] - [60.0, 2.0] + np.random.default_rng(0).normal(0, 0.3, (4, 2))
    result = match_paper(blobs(left), blobs(right))
    assert not result.ambiguous
    assert set(zip(result.left_index.tolist(), result.right_index.tolist(), strict=True)) == {(0, 1), (1, 3), (2, 0),
                                                                                               (3, 2)}


def test_algorithm1_reports_ambiguous_correspondence() -> None:
    # one left feature, two right ones: each right feature's geometry fits it equally well
    tie = match_paper(blobs([[300.0, 200.0]]), blobs([[240.0, 200.0], [360.0, 200.0]]))
    assert tie.ambiguous
    # relative geometries that agree nowhere: no correspondence within the error bound
    left = [[100.0, 100.0], [200.0, 100.0], [150.0, 180.0]]
    right = [[100.0, 100.0], [110.0, 300.0], [400.0, 120.0]]
    unrelated = match_paper(blobs(left), blobs(right), MatcherConfig(max_geometry_error_px=20.0))
    assert unrelated.ambiguous and len(unrelated) < 3


def test_algorithm1_on_a_rendered_frame() -> None:
    scenario = get_scenario("static-d1.34-a+0.00")
    frame = next(render_frames(scenario, RIG, seed=1, frames=1))
    bl, br = detect(frame.left), detect(frame.right)
    result = match_paper(bl, br)
    assert not result.ambiguous
    pairs = set(zip(result.left_index.tolist(), result.right_index.tolist(), strict=True))
    assert pairs == true_pairs(frame, scenario.bodies[0], bl, br)


# --- epipolar --------------------------------------------------------------
def test_epipolar_matching_with_distractors() -> None:
    scenario = get_scenario("clutter")
    matcher = EpipolarMatcher(RIG)
    for frame in render_frames(scenario, RIG, seed=2, frames=10):
        bl, br = detect(frame.left), detect(frame.right)
        result = matcher.match(bl, br)
        pairs = set(zip(result.left_index.tolist(), result.right_index.tolist(), strict=True))
        assert true_pairs(frame, scenario.bodies[0], bl, br) <= pairs
        # the blob only the left camera sees stays unmatched
        lonely = int(np.argmin(np.linalg.norm(bl.uv - [470.0, 120.0], axis=1)))
        assert lonely in result.unmatched_left.tolist()


def test_positive_depth_and_working_range() -> None:
    # a right blob to the right of its left partner would lie behind the cameras
    result = match_epipolar(RIG, blobs([[300.0, 240.0]]), blobs([[340.0, 240.0]]))
    assert len(result) == 0
    near = RIG.rectification.fx * RIG.rectification.baseline / 1.0  # disparity at 1 m
    assert len(match_epipolar(RIG, blobs([[300.0, 240.0]]), blobs([[300.0 - near, 240.0]]))) == 1


def test_matcher_learns_a_rigs_residual_rectification() -> None:
    """Track with a rig whose extrinsic rotation is off by 0.6 deg: rows disagree by ~3 px."""
    scenario = get_scenario("angular-w0.40")
    tilt, _ = cv2.Rodrigues(np.array([0.0105, 0.0, 0.0]))
    wrong = StereoRig(RIG.image_size, RIG.left, RIG.right, tilt @ RIG.R, RIG.T)
    matcher = EpipolarMatcher(wrong, MatcherConfig(max_epipolar_px=1.0))
    strict = MatcherConfig(learn_rectification=False, max_epipolar_px=1.0)
    counts, strict_counts, residuals = [], [], []
    for frame in render_frames(scenario, RIG, seed=4, frames=60):
        bl, br = detect(frame.left), detect(frame.right)
        result = matcher.match(bl, br)
        counts.append(len(result))
        strict_counts.append(len(match_epipolar(wrong, bl, br, strict)))
        residuals.append(triangulate_matches(wrong, result, 10.0).reprojection_error)
    assert min(strict_counts) < 3  # taken as it is, the rig's rectification rejects true pairs
    assert counts[-30:] == [3] * 30
    assert matcher.scale is not None and matcher.gate < 1.5
    assert np.concatenate(residuals[-30:]).max() < 0.5  # with the learned offset removed, the rays meet


def test_matcher_keeps_its_last_learning_window_of_pairs_oldest_first() -> None:
    """The row-offset fit sees the newest ``learning_window`` pairs in arrival order, however they arrived."""
    matcher = EpipolarMatcher(RIG, MatcherConfig(learning_window=7))
    arrived = np.arange(4 * 23, dtype=np.float64).reshape(23, 4)
    for chunk in np.split(arrived, [3, 4, 9, 10, 18]):  # batches of 3, 1, 5, 1, 8 and 5 pairs
        matcher._learn(chunk)
        kept = min(matcher._written, 7)
        np.testing.assert_array_equal(matcher._samples(), arrived[:matcher._written][-kept:])
    matcher._learn(arrived)  # more at once than the window holds
    np.testing.assert_array_equal(matcher._samples(), arrived[-7:])


def test_gated_costs_are_the_row_error_and_radius_terms_inside_the_gates() -> None:
    """Each pair's cost is |rectified row difference - learned offset| + w |radius difference| where the row
    error and the disparity are within their gates, and NOT_A_PAIR elsewhere (written out in numpy here)."""
    rng = np.random.default_rng(4)
    width, height = 640.0, 480.0
    for _ in range(200):
        n_left, n_right = int(rng.integers(1, 8)), int(rng.integers(1, 8))
        rect_left = rng.uniform([0, 0], [width, height], (n_left, 2))
        rect_right = rect_left[rng.integers(0, n_left, n_right)] - [rng.uniform(-20, 120), 0.0]
        rect_right[:, 1] += rng.normal(0, 3, n_right)
        coefficients = rng.normal(0, [1.0, 2.0, 2.0, 3.0])
        radius_left, radius_right = rng.uniform(1, 6, n_left), rng.uniform(1, 6, n_right)
        gate, low, high = float(rng.uniform(0.5, 6)), float(rng.uniform(0, 20)), float(rng.uniform(60, 150))
        weight = 0.2
        cost, gated, any_gated = _gated_costs(rect_left, rect_right, coefficients, width, height, gate, low, high,
                                              radius_left, radius_right, weight)
        disparity = rect_left[:, :1] - rect_right[None, :, 0]
        offset = LinearRowOffset(coefficients, width, height).at(rect_left[:, :1], rect_left[:, 1:2], disparity)
        row_error = np.abs(rect_left[:, 1:2] - rect_right[None, :, 1] - offset)
        inside = (row_error <= gate) & (disparity >= low) & (disparity <= high)
        expected = np.where(inside, row_error + weight * np.abs(radius_left[:, None] - radius_right[None]), NOT_A_PAIR)
        assert np.array_equal(gated, inside) and any_gated == inside.any()
        assert np.allclose(cost, expected, rtol=1e-15, atol=0)


def test_median_is_numpys() -> None:
    rng = np.random.default_rng(5)
    for n in range(1, 70):
        values = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3)
        assert _median(values) == float(np.median(values))
