from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from mmtrack.bodies import BodyModel, distance_tolerance, identify_bodies, load_bodies, pairwise_distances
from mmtrack.errors import InputFileError
from mmtrack.pipeline import FramePipeline
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import PLATE_MARKERS, get_scenario, paper_rig
from tests.helpers import true_image_centres

RIG = paper_rig()
SQUARE = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], float)


def test_identifies_points_in_any_order_with_extras_and_a_missing_marker() -> None:
    body = BodyModel("plate4", 1, np.vstack([PLATE_MARKERS, [[-0.075, 0.070, 0.0]]]), 0.03)
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)
    seen = body.markers[[3, 0, 2]] @ R.T + [0.1, 0.0, 1.2]  # marker 1 hidden
    glints = rng.uniform(-0.3, 0.3, (5, 3)) + [0.1, 0.0, 1.2]
    points = np.vstack([glints[:2], seen[0], glints[2:], seen[1:]])
    found = identify_bodies([body], points)
    assert len(found) == 1
    assignment = dict(zip(found[0].marker_index.tolist(), found[0].point_index.tolist(), strict=True))
    assert assignment == {3: 2, 0: 6, 2: 7}


def test_three_marker_body_needs_all_three() -> None:
    body = BodyModel("plate", 1, PLATE_MARKERS, 0.03)
    assert identify_bodies([body], PLATE_MARKERS[:2]) == []
    assert len(identify_bodies([body], PLATE_MARKERS + 0.5)) == 1


def test_two_bodies_never_share_a_point() -> None:
    a = BodyModel("a", 1, PLATE_MARKERS, 0.03)
    b = BodyModel("b", 2, np.array([[0, 0, 0], [0.11, 0, 0], [0.03, 0.09, 0], [0.15, 0.06, 0]]), 0.03)
    points = np.vstack([PLATE_MARKERS + [0.5, 0, 1], b.markers + [-0.4, 0, 1.5]])
    found = {m.body.name: set(m.point_index.tolist()) for m in identify_bodies([a, b], points)}
    assert found == {"a": {0, 1, 2}, "b": {3, 4, 5, 6}}


def test_clutter_trial_body_found_in_every_frame() -> None:
    scenario = get_scenario("clutter")
    pipeline = FramePipeline(RIG, scenario.bodies)
    for frame in render_frames(scenario, RIG, seed=5, frames=30):
        measurement = pipeline.process(frame.left, frame.right, frame.t)
        assert len(measurement.points) > 3  # glints triangulate too
        observation = measurement.body("plate")
        assert observation is not None
        assert np.linalg.norm(observation.fit.t - frame.truth["plate"][:3, 3]) < 0.005


def test_hidden_marker_of_four_still_tracked() -> None:
    scenario = get_scenario("occlusion")
    pipeline = FramePipeline(RIG, scenario.bodies)
    frames = list(render_frames(scenario, RIG, seed=6, frames=60))[30:60]  # marker 2 hidden
    for frame in frames:
        observation = pipeline.process(frame.left, frame.right, frame.t).body("plate4")
        assert observation is not None and 2 not in observation.marker_index.tolist()
        assert np.linalg.norm(observation.fit.t - frame.truth["plate4"][:3, 3]) < 0.005


def test_two_bodies_identified_and_never_swapped() -> None:
    scenario = get_scenario("two-bodies")
    pipeline = FramePipeline(RIG, scenario.bodies)
    found = {"plate": 0, "wand": 0}
    frames = list(render_frames(scenario, RIG, seed=7))
    for frame in frames:
        measurement = pipeline.process(frame.left, frame.right, frame.t)
        for observation in measurement.bodies:
            truth = frame.truth[observation.body.name]
            # a swap puts markers of one body (or the wrong marker of the right body) where they are not
            left, right = true_image_centres(RIG, observation.body, truth)
            markers = observation.marker_index
            seen = observation.seen_left
            assert np.abs(observation.observations.uv_left[seen] - left[markers[seen]]).max() < 0.5
            seen = observation.seen_right
            assert np.abs(observation.observations.uv_right[seen] - right[markers[seen]]).max() < 0.5
            assert np.linalg.norm(observation.fit.t - truth[:3, 3]) < 0.01
            found[observation.body.name] += 1
    assert min(found.values()) >= 0.99 * len(frames)


# --- the bodies file ---------------------------------------------------------
def write(tmp_path: Path, bodies) -> Path:
    path = tmp_path / "bodies.yaml"
    path.write_text(yaml.safe_dump({"bodies": bodies}))
    return path


def entry(name="plate", body_id=1, markers=None, **extra):
    markers = PLATE_MARKERS.tolist() if markers is None else markers
    return {"name": name, "id": body_id, "marker_diameter": 0.03, "markers": markers, **extra}


def test_loads_the_contract_example(tmp_path: Path) -> None:
    markers = [[-0.050, 0.050, 0.0], [-0.050, -0.020, 0.0], [0.050, -0.050, 0.0]]
    bodies = load_bodies(write(tmp_path, [entry(markers=markers)]))
    assert bodies[0].name == "plate" and bodies[0].markers.shape == (3, 3)


@pytest.mark.parametrize(
    "bodies, message",
    [
        ([entry(), entry("copy", 2)], "bodies 'plate' and 'copy' cannot be told apart"),
        ([entry(markers=SQUARE.tolist()), entry("tri", 2, markers=SQUARE[:3].tolist())], "cannot be told apart"),
        ([entry(), entry(body_id=2)], "share the name 'plate'"),
        ([entry(), entry("other", 1, markers=SQUARE.tolist())], "share the id 1"),
        ([entry(markers=[[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]])], "collinear"),
        ([entry(markers=[[0, 0, 0], [0.1, 0, 0]])], "at least 3 are needed"),
        ([entry(markers=[[0, 0], [0.1, 0], [0, 0.1]])], "list of [x, y, z]"),
        ([entry(colour="red")], "unknown key 'colour'"),
        ([{"name": "x", "id": 1, "markers": SQUARE.tolist()}], "missing key 'marker_diameter'"),
        ([entry(marker_diameter=-1)], "marker_diameter must be a positive number"),
    ],
)
def test_bad_bodies_are_refused(tmp_path: Path, bodies, message: str) -> None:
    path = write(tmp_path, bodies)
    with pytest.raises(InputFileError) as info:
        load_bodies(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_empty_and_not_yaml(tmp_path: Path) -> None:
    path = tmp_path / "b.yaml"
    path.write_text("bodies: []\n")
    with pytest.raises(InputFileError, match="non-empty list"):
        load_bodies(path)
    path.write_text("bodies: [\n")
    with pytest.raises(InputFileError, match="not valid YAML"):
        load_bodies(path)


def test_congruence_search_agrees_with_trying_every_ordering() -> None:
    """The pruned search finds exactly the clashes that trying every ordering of every subset finds."""
    import itertools

    from mmtrack.bodies import _congruent_subset

    def every_ordering(small, large, tolerance):
        d_small = np.linalg.norm(small[:, None] - small[None], axis=2)
        d_large = np.linalg.norm(large[:, None] - large[None], axis=2)
        return any(np.all(np.abs(d_large[np.ix_(s, s)] - d_small) <= tolerance)
                   for s in itertools.permutations(range(len(large)), len(small)))

    rng = np.random.default_rng(7)
    clashes = 0
    for trial in range(300):
        n = int(rng.integers(3, 7))
        m = int(rng.integers(3, n + 1))
        large = rng.uniform(-0.1, 0.1, (n, 3))
        if trial % 3 == 0:  # a moved, reordered, noisy subset of the larger body: a clash within a loose tolerance
            R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            small = large[rng.permutation(n)[:m]] @ R.T + rng.normal(0, 0.001, (m, 3))
        else:
            small = rng.uniform(-0.1, 0.1, (m, 3))
        tolerance = float(rng.choice([0.002, 0.006, 0.02]))
        expected = every_ordering(small, large, tolerance)
        assert _congruent_subset(small, large, tolerance) == expected
        clashes += expected
    assert 60 <= clashes <= 250  # both outcomes exercised


def test_bodies_of_twelve_markers_load(tmp_path) -> None:
    """Four 12-marker bodies: trying every ordering would take hours (12!/0! per pair)."""
    rng = np.random.default_rng(3)
    bodies = []
    for i in range(4):
        markers = []
        while len(markers) < 12:  # at least 4 cm apart
            candidate = rng.uniform(-0.2, 0.2, 3) * [1, 1, 0.3]
            if all(np.linalg.norm(candidate - other) > 0.04 for other in markers):
                markers.append(candidate)
        bodies.append({"name": f"body{i}", "id": i + 1, "marker_diameter": 0.015,
                       "markers": np.round(markers, 4).tolist()})
    path = tmp_path / "bodies.yaml"
    path.write_text(yaml.safe_dump({"bodies": bodies}))
    assert [len(b) for b in load_bodies(path)] == [12] * 4


def test_markers_in_millimetres_and_unknown_keys_get_hints(tmp_path, caplog) -> None:
    path = tmp_path / "bodies.yaml"
    path.write_text(yaml.safe_dump({"bodys": 1, "bodies": [{"name": "plate", "id": 1, "marker_diameter": 0.03,
                                                             "markers": [[-90, -50, 0], [70, -50, 0], [60, 75, 0]]}]}))
    with caplog.at_level("WARNING", logger="mmtrack"):
        load_bodies(path)
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2
    assert "unknown top-level key 'bodys'" in messages[0] and "in millimetres" in messages[1]


def test_distance_tolerance_is_each_distance_s_first_order_sigma() -> None:
    """The tolerance is ``max(floor, sigmas * sigma_d)``, and sigma_d is what sampling the two points gives."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(2, 7))
        points = rng.normal(size=(n, 3)) * rng.uniform(0.05, 0.5) + [0, 0, rng.uniform(0.5, 4.0)]
        factor = rng.normal(size=(n, 3, 3)) * rng.uniform(1e-4, 3e-3)
        covariance = factor @ factor.transpose(0, 2, 1)
        floor, sigmas = float(rng.uniform(1e-4, 5e-3)), 4.0
        distances, tolerances = pairwise_distances(points, floor, covariance, sigmas)
        assert np.allclose(distances, np.linalg.norm(points[:, None] - points[None], axis=2), rtol=1e-15, atol=0)
        assert np.array_equal(distance_tolerance(points, floor, covariance, sigmas), tolerances)
        a, b = rng.choice(n, 2, replace=False)
        samples = 20000
        drawn_a = rng.multivariate_normal(points[a], covariance[a], samples)
        drawn_b = rng.multivariate_normal(points[b], covariance[b], samples)
        sigma_d = np.std(np.linalg.norm(drawn_a - drawn_b, axis=1))
        # first order holds while sigma << distance; the sampled std's own error is sigma / sqrt(2 N), here 0.5 %
        expected = max(floor, sigmas * sigma_d)
        assert abs(tolerances[a, b] - expected) <= 0.03 * expected + 1e-12
        assert np.all(tolerances >= floor) and np.array_equal(tolerances, tolerances.T)
    assert np.array_equal(pairwise_distances(points, floor)[1], np.full((n, n), floor))
