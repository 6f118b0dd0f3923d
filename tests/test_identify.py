"""Identification as hypothesis testing, on ideal detections of known poses."""

from __future__ import annotations

import numpy as np

from mmtrack.bodies import BodyModel
from mmtrack.config import TrackerConfig
from mmtrack.detect import Blobs
from mmtrack.identify import Identifier
from mmtrack.match import match_epipolar
from mmtrack.triangulate import triangulate_matches
from tests.conftest import make_rig
from tests.helpers import true_image_centres

RIG = make_rig()
SIGMA = 0.02  # px: a dim far blob's


def blobs_of(uv: np.ndarray, rng: np.random.Generator) -> Blobs:
    n = len(uv)
    noisy = uv + rng.normal(0.0, SIGMA, uv.shape)
    return Blobs(noisy, np.full(n, 2.0), np.full(n, 12.0), np.full(n, 80.0), np.full(n, 500.0), np.full(n, SIGMA))


def pose(angle: float, position) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = position
    return T


def frame(bodies, poses, rng, extra_left=(), extra_right=()):
    """Ideal detections of every body at its pose (plus extra blobs), matched and triangulated."""
    left, right = [], []
    for body, T in zip(bodies, poses, strict=True):
        l, r = true_image_centres(RIG, body, T)
        left.append(l)
        right.append(r)
    left = np.vstack(left + [np.array(extra_left).reshape(-1, 2)])
    right = np.vstack(right + [np.array(extra_right).reshape(-1, 2)])
    blobs_left, blobs_right = blobs_of(left, rng), blobs_of(right, rng)
    matches = match_epipolar(RIG, blobs_left, blobs_right)
    points = triangulate_matches(RIG, matches, 2.0, blobs_left.sigma[matches.left_index],
                                 blobs_right.sigma[matches.right_index])
    return blobs_left, blobs_right, points


def test_distances_alone_cannot_tell_but_the_images_can() -> None:
    """A nearly isosceles triangle at 2.5 m: its two orderings are 8 mm apart in distances, inside the tolerance."""
    body = BodyModel("tri", 1, np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.064, 0.10, 0.0]]), 0.02)
    identifier = Identifier(RIG, [body], TrackerConfig())
    rng = np.random.default_rng(0)
    T = pose(0.3, [0.05, -0.02, 2.5])
    blobs_left, blobs_right, points = frame([body], [T], rng)
    result = identifier.identify(blobs_left, blobs_right, points)
    hypotheses = [h for h in result.hypotheses if h.body is body]
    assert len(hypotheses) >= 2  # the distances let a wrong ordering through...
    found = result.body("tri")
    assert found is not None  # ...the reprojection does not
    assert np.linalg.norm(found.fit.t - T[:3, 3]) < 0.01
    assert np.linalg.norm(found.fit.R @ T[:3, :3].T - np.eye(3)) < 0.02
    best = min(hypotheses, key=lambda h: h.score)
    assert all(h.score - best.score >= 10 for h in hypotheses if h is not best and best.conflicts(h))


def test_a_symmetric_body_is_reported_ambiguous_not_guessed() -> None:
    """Spheres on an isosceles triangle: swapping the base markers fits as well, turned over."""
    markers = np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.06, 0.10, 0.0]])
    body = BodyModel("iso", 1, markers, 0.02, marker_type="sphere")
    identifier = Identifier(RIG, [body], TrackerConfig())
    blobs_left, blobs_right, points = frame([body], [pose(0.0, [0.0, 0.0, 1.2])], np.random.default_rng(1))
    result = identifier.identify(blobs_left, blobs_right, points)
    assert result.accepted == [] and result.ambiguous == ["iso"]
    # discs only reflect towards the side they face: turned over, the same triangle would be unseen
    discs = BodyModel("iso", 1, markers, 0.02)
    assert Identifier(RIG, [discs], TrackerConfig()).identify(blobs_left, blobs_right, points).body("iso")


def test_a_body_seen_with_three_of_its_six_markers_is_found() -> None:
    markers = np.array([[0, 0, 0], [0.15, 0, 0], [0.03, 0.11, 0], [0.17, 0.08, 0.02], [0.08, -0.05, 0.03],
                        [-0.04, 0.06, 0.01]], float)
    body = BodyModel("six", 1, markers, 0.02)
    shown = BodyModel("six", 1, markers[[0, 3, 4]], 0.02)  # what the cameras see: three of them
    T = pose(-0.2, [0.1, 0.05, 1.5])
    blobs_left, blobs_right, points = frame([shown], [T], np.random.default_rng(2))
    found = Identifier(RIG, [body], TrackerConfig()).identify(blobs_left, blobs_right, points).body("six")
    assert found is not None and sorted(found.marker_index.tolist()) == [0, 3, 4]
    assert np.linalg.norm(found.fit.t - T[:3, 3]) < 0.005


def test_two_bodies_share_one_search_and_no_detection() -> None:
    a = BodyModel("a", 1, np.array([[0, 0, 0], [0.11, 0, 0], [0.03, 0.09, 0], [0.15, 0.06, 0]], float), 0.02)
    b = BodyModel("b", 2, np.array([[0, 0, 0], [0.09, 0.02, 0], [-0.02, 0.12, 0], [0.07, 0.13, 0.03]], float), 0.02)
    poses = [pose(0.1, [-0.25, 0.0, 1.6]), pose(-0.3, [0.25, 0.05, 1.8])]
    glints_left = [[300.0, 200.0], [360.0, 260.0]]
    glints_right = [[270.0, 201.0], [330.0, 259.0]]
    blobs_left, blobs_right, points = frame([a, b], poses, np.random.default_rng(3), glints_left, glints_right)
    result = Identifier(RIG, [a, b], TrackerConfig()).identify(blobs_left, blobs_right, points)
    assert {o.body.name for o in result.accepted} == {"a", "b"}
    used = [j for o in result.accepted for j in o.blob_left[o.seen_left]]
    assert len(used) == len(set(used))
    for o, T in zip(sorted(result.accepted, key=lambda o: o.body.name), poses, strict=True):
        assert np.linalg.norm(o.fit.t - T[:3, 3]) < 0.005


def test_a_seen_disc_body_is_never_refused_as_facing_away_and_its_back_is() -> None:
    """faces_away on randomized flat bodies, ranges, point noise and viewing angles up to 89.5 degrees.

    At the Kabsch rotation of a body's own noisy points it must never refuse: its 3-sigma margin covers
    Kabsch's error, which grows as sigma / rho. Turned 180 degrees about an axis in its plane, the body
    shows its back: it must refuse exactly when every disc is turned away from both cameras beyond that
    margin (computed here the long way)."""
    from mmtrack.geometry import so3_exp
    from mmtrack.identify import faces_away
    from mmtrack.pose import kabsch

    def turn(axis: np.ndarray, angle: float) -> np.ndarray:
        return so3_exp(axis / np.linalg.norm(axis) * angle)

    rng = np.random.default_rng(11)
    backs_refused = 0
    for _ in range(400):
        count = int(rng.integers(3, 7))
        model = np.c_[rng.uniform(-0.08, 0.08, (count, 2)), np.zeros(count)]
        body = BodyModel("flat", 1, model, 0.02)  # discs facing -z of the body
        depth = rng.uniform(0.3, 3.0)
        centre = np.array([rng.uniform(-0.3, 0.3) * depth, rng.uniform(-0.2, 0.2) * depth, depth])
        # turned so that its discs face the left camera at a random angle, from head-on to grazing
        angle = np.radians(rng.uniform(0.0, 89.5))
        R_true = turn(rng.normal(size=3), rng.uniform(0, 2 * np.pi))
        towards = -centre / np.linalg.norm(centre)
        normal = R_true @ body.kernel_normal
        axis = np.cross(normal, towards)
        R_true = turn(axis, np.arctan2(np.linalg.norm(axis), np.dot(normal, towards)) - angle) @ R_true
        sigma = rng.uniform(1e-4, 1e-2) * depth
        shape = np.array([0.3, 0.3, 1.0])  # deeper than wide, as triangulation's
        covariance = np.tile(np.diag(shape) * sigma**2, (count, 1, 1))
        seen = model @ R_true.T + centre + rng.normal(0.0, 1.0, (count, 3)) * np.sqrt(shape) * sigma
        markers = np.arange(count)
        R, _ = kabsch(model, seen)
        assert not faces_away(RIG, body, markers, seen, covariance, R), (np.degrees(angle), sigma)

        back = R @ turn(np.r_[rng.normal(size=2), 0.0], np.pi)
        rho = np.sqrt(np.mean(np.sum((model - model.mean(axis=0)) ** 2, axis=1)))
        delta = 3 * np.sqrt(np.trace(covariance[0])) / rho
        facing = [-(points @ (R_side @ back @ body.kernel_normal)) / np.linalg.norm(points, axis=1)
                  for points, R_side in ((seen, np.eye(3)), (seen @ RIG.R.T + RIG.T, RIG.R))]
        expected = delta < np.pi / 2 and bool(np.max(facing) < -np.sin(delta))
        assert faces_away(RIG, body, markers, seen, covariance, back) == expected
        backs_refused += expected
    assert backs_refused > 100  # the check was put to the test


def test_too_few_free_points_identify_nothing_and_enough_do() -> None:
    """Below ``min_markers`` usable points no assignment can reach it, and identification stops there (a
    coasting body's frames): with one detection too few claimed away it finds the body, with one more not."""
    body = BodyModel("quad", 1, np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.0], [0.05, 0.09, 0.0],
                                          [0.02, 0.04, 0.06]]), 0.02, marker_type="sphere")
    config = TrackerConfig()
    identifier = Identifier(RIG, [body], config)
    blobs_left, blobs_right, points = frame([body], [pose(0.2, [0.03, 0.01, 1.4])], np.random.default_rng(3))
    assert len(points) == 4
    free_right = np.ones(len(blobs_right), bool)
    spare = 4 - config.identification.min_markers
    free_right[points.right_index[:spare]] = False
    assert identifier.identify(blobs_left, blobs_right, points, free_right=free_right).body("quad") is not None
    free_right[points.right_index[spare]] = False
    result = identifier.identify(blobs_left, blobs_right, points, free_right=free_right)
    assert result.accepted == [] and result.hypotheses == [] and result.ambiguous == []


def test_the_compiled_refinement_tests_every_hypothesis_as_the_general_path_does(monkeypatch) -> None:
    """associate_and_refit is the general association / fit loop in one call: on random bodies, poses and glints
    every hypothesis comes out the same, bit for bit, with it and without it (and it did the work)."""
    import mmtrack.identify as identify_module

    compiled = identify_module.associate_and_refit
    calls = {"fitted": 0}

    def counted(*args, **kwargs):
        out = compiled(*args, **kwargs)
        calls["fitted"] += out is not None and out.observation is not None
        return out

    rng = np.random.default_rng(7)
    for _ in range(12):
        bodies = [BodyModel(name, k, rng.uniform(-0.08, 0.08, (int(rng.integers(3, 7)), 3)) * [1, 1, 0.3], 0.02)
                  for k, name in enumerate(("a", "b")[:int(rng.integers(1, 3))])]
        poses = [pose(float(rng.uniform(-0.6, 0.6)), [0.3 * k - 0.15, rng.uniform(-0.1, 0.1), rng.uniform(0.8, 2.5)])
                 for k in range(len(bodies))]
        glints = int(rng.integers(0, 3))
        left = rng.uniform([100, 100], [540, 380], (glints, 2))
        right = left - [rng.uniform(20, 60), 0.0]
        blobs_left, blobs_right, points = frame(bodies, poses, rng, left, right)
        identifier = Identifier(RIG, bodies, TrackerConfig())
        monkeypatch.setattr(identify_module, "associate_and_refit", counted)
        fused = identifier.identify(blobs_left, blobs_right, points)
        monkeypatch.setattr(identify_module, "associate_and_refit", lambda *args, **kwargs: None)
        general = identifier.identify(blobs_left, blobs_right, points)
        assert len(fused.hypotheses) == len(general.hypotheses)
        for a, b in zip(fused.hypotheses, general.hypotheses, strict=True):
            assert (a.score, a.chi2, a.dof, a.passed, a.claims()) == (b.score, b.chi2, b.dof, b.passed, b.claims())
            for x, y in ((a.fit.R, b.fit.R), (a.fit.t, b.fit.t), (a.fit.covariance, b.fit.covariance),
                         (a.observation.observations.uv_right, b.observation.observations.uv_right),
                         (a.observation.observations.sigma_left, b.observation.observations.sigma_left),
                         (a.observation.shift_left, b.observation.shift_left),
                         (a.association.distance_right, b.association.distance_right),
                         (a.association.corrections.row_offset, b.association.corrections.row_offset)):
                assert np.array_equal(x, y, equal_nan=True)
        assert [o.body.name for o in fused.accepted] == [o.body.name for o in general.accepted]
    assert calls["fitted"] > 12
