"""The generalization suite in CI: twenty generated scenes, none of them the paper's.

Random rigs (5-15 cm, toe-in and roll, 250-900 px, 640x480 to 1280x800, strong
distortion), bodies (3-6 markers, flat or raised, discs or spheres of 10-40 mm,
origin off the centroid, one or two), ranges out to where a marker is 3 px wide,
held poses with jumps and smooth motion with blur. ``mmtrack bench
--generalization`` runs hundreds and prints the distributions.
"""

from __future__ import annotations

import numpy as np
import pytest

from mmtrack.config import SmootherConfig
from mmtrack.eval.suite import BodyScore, score_scene
from mmtrack.sim.generalization import generate_scene, marker_visibility, random_body, random_rig, self_ambiguity

SEEDS = range(20)


@pytest.fixture(scope="module")
def scores() -> list[BodyScore]:
    out = []
    for seed in SEEDS:
        out += score_scene(generate_scene(seed, frames=30))
    for score in out:
        print(score.line())
    return out


def test_every_body_is_tracked_where_three_markers_are_seen(scores) -> None:
    for score in scores:
        assert score.tracked >= 0.99, score.line()


def test_no_wrong_identification_anywhere(scores) -> None:
    """A rotation error above 0.2 rad is a wrong assignment of markers, not noise (noise is ~1e-3 rad)."""
    assert sum(s.flips for s in scores) == 0
    assert sum(s.flips_per_frame for s in scores) == 0


def test_jumps_are_reacquired_within_two_frames(scores) -> None:
    lags = [lag for s in scores for lag in s.reacquire]
    assert lags, "the suite has held poses with jumps"
    assert max(lags) <= 2


def test_correct_frames_are_not_gated_out(scores) -> None:
    """The gate is at p = 1 - 1e-6: about none of ~750 followed frames should fail it."""
    followed = sum(s.followed_frames for s in scores)
    rejected = sum(s.false_rejections for s in scores)
    print(f"false rejections: {rejected} of {followed}")
    assert followed > 500
    assert rejected <= 0.01 * followed


def test_per_frame_error_is_near_the_cramer_rao_bound(scores) -> None:
    """The median error over the median error an efficient estimator would make on the same frames.

    The bound comes from the frames' own pixels (optics, blur, noise, saturation). Near and
    saturated in a strong lens, the bound is a thousandth of a pixel and the fit of a saturated
    disc's edge carries a bias of ~0.005 px (the edge's blur is stretched unequally across the blob),
    3x the bound there; the median over the suite is the figure to hold, each body a regression
    guard (centroids of the previous detector were 2-5x at every range).
    """
    efficiency = np.array([s.efficiency for s in scores])
    print(f"efficiency: median {np.median(efficiency):.2f}, max {efficiency.max():.2f}")
    assert np.median(efficiency) <= 1.3
    assert efficiency.max() <= 4.0


def test_smoothing_helps_on_smooth_motion(scores) -> None:
    """Smoothed over per-frame RMSE: well below one in the median, never worse by more than the markers' prior.

    Up close a per-frame pose is good to ~20 um, as good as the smoother's own prior on the
    marker positions (``landmark_sigma``): there smoothing cannot help and may cost that much.
    """
    smooth = [s for s in scores if s.kind == "smooth"]
    ratios = np.array([s.smoothing for s in smooth])
    print(f"smoothed / per-frame RMSE on smooth motion: median {np.median(ratios):.2f}, max {ratios.max():.2f}")
    assert np.median(ratios) <= 0.8
    landmark_sigma = SmootherConfig().landmark_sigma
    for s in smooth:
        assert s.smoothing * s.p_rmse_per_frame - s.p_rmse_per_frame <= landmark_sigma, s.line()


def test_filtered_covariances_are_honest_or_conservative(scores) -> None:
    """Pooled NEES of the filtered estimates: 6 when honest; below it where priors are conservative.

    The markers' prior (20 um) and the detector's floor (0.002 px) are deliberately wider than
    a simulator needs, so the pooled NEES sits below 6 but must not fall to a uselessly wide
    covariance, nor exceed the chi-square's own range.
    """
    weighted = sum(s.nees * s.nees_count for s in scores if s.nees_count)
    count = sum(s.nees_count for s in scores)
    pooled = weighted / count
    print(f"pooled NEES {pooled:.2f} over {count} estimates")
    assert 2.0 <= pooled <= 8.0


def test_generated_rigs_have_lenses_that_invert() -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        rig = random_rig(rng)
        width, height = rig.image_size
        corners = np.array([[0.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])
        for camera in (rig.left, rig.right):
            back = camera.project(np.hstack([camera.normalize(corners), np.ones((3, 1))]))
            np.testing.assert_allclose(back, corners, atol=1e-6)
        assert 0.05 <= rig.baseline <= 0.151


def test_generated_bodies_are_asymmetric_and_told_apart() -> None:
    rng = np.random.default_rng(4)
    first = random_body(rng, "a", 1)
    second = random_body(rng, "b", 2, [first])
    for body in (first, second):
        assert 3 <= len(body) <= 6
        assert self_ambiguity(body.markers) >= 0.01
        assert np.linalg.norm(body.markers.mean(axis=0)) >= 0.02  # the origin is off the centroid


def test_merged_markers_do_not_count_as_seen() -> None:
    scene = generate_scene(1)
    body = scene.bodies[0]
    T = scene.poses[body.name](0.0)
    assert marker_visibility(scene.rig, body, T).both == len(body)
    # a second copy of the first marker 1 mm behind it merges with it in both images
    twin = (body.markers[:1] @ T[:3, :3].T + T[:3, 3] + [0.0, 0.0, 0.001], body.marker_diameter / 2)
    merged = marker_visibility(scene.rig, body, T, others=[twin])
    assert not merged.left[0] and not merged.right[0] and merged.both == len(body) - 1
