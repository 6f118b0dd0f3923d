from __future__ import annotations

import numpy as np
import pytest

from mmtrack.detect import BlobDetector, DetectorConfig, background_and_noise, detect
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import get_scenario, paper_rig
from tests.helpers import nearest_errors, true_image_centres

RIG = paper_rig()


def detection_errors(name: str, config: DetectorConfig, frames: int = 20, seed: int = 3):
    scenario = get_scenario(name)
    body = scenario.bodies[0]
    errors, sigmas, counts = [], [], []
    left_detector, right_detector = BlobDetector(config), BlobDetector(config)
    for frame in render_frames(scenario, RIG, seed=seed, frames=frames):
        truth_left, truth_right = true_image_centres(RIG, body, frame.truth[body.name])
        views = ((left_detector, frame.left, truth_left), (right_detector, frame.right, truth_right))
        for detector, image, truth in views:
            blobs = detector.detect(image)
            counts.append(len(blobs))
            errors.append(nearest_errors(blobs.uv, truth))
            for target in truth:
                if len(blobs):
                    sigmas.append(blobs.sigma[np.argmin(np.linalg.norm(blobs.uv - target, axis=1))])
    return np.vstack(errors), np.array(sigmas), np.array(counts)


@pytest.mark.parametrize("name", ["static-d0.90-a+0.00", "static-d1.34-a+0.17", "static-d1.78-a-0.34"])
def test_centroid_detector_is_accurate_and_knows_its_sigma(name: str) -> None:
    errors, sigmas, counts = detection_errors(name, DetectorConfig())
    assert np.all(counts == 3) and len(errors) == len(counts) * 3
    rms = float(np.sqrt(np.mean(errors**2)))  # per axis
    # the reported sigma is the noise-propagated centroid sigma: the measured scatter must agree
    predicted = float(np.sqrt(np.mean(sigmas**2)))
    assert 0.6 <= rms / predicted <= 1.6
    if get_scenario(name).parameters["distance"] < 1.5:
        # 30 mm discs nearer than 1.5 m are >= 5.7 px wide: the 0.03 px target holds; beyond, the
        # read-noise limit itself (predicted) exceeds it and the check above is the honest one
        assert rms <= 0.03
    print(f"{name}: centroid RMS {rms:.4f} px per axis, predicted {predicted:.4f} px")


def test_centroid_method_beats_the_paper_ellipse_fit() -> None:
    centroid, _, _ = detection_errors("static-d0.90-a+0.00", DetectorConfig())
    paper, _, counts = detection_errors("static-d0.90-a+0.00", DetectorConfig(method="paper"))
    assert np.all(counts == 3)
    rms_centroid, rms_paper = np.sqrt(np.mean(centroid**2)), np.sqrt(np.mean(paper**2))
    print(f"centroid {rms_centroid:.4f} px vs ellipse fit {rms_paper:.4f} px")
    assert rms_centroid * 3 < rms_paper


def test_auto_threshold_finds_dim_far_markers_a_fixed_one_misses() -> None:
    frame = next(render_frames(get_scenario("static-d2.23-a+0.00"), RIG, seed=1, frames=1))
    auto = detect(frame.left)
    assert len(auto) == 3 and auto.peak.max() < 120  # dim: a peak well below saturation
    fixed = detect(frame.left, DetectorConfig(threshold=100.0))
    assert len(fixed) < 3


def test_green_visible_light_is_rejected_on_colour_frames() -> None:
    scenario = get_scenario("clutter")
    frame = next(render_frames(scenario, RIG, seed=1, frames=1))
    near_green = lambda blobs: np.linalg.norm(blobs.uv - [540.0, 400.0], axis=1).min()  # noqa: E731
    assert near_green(detect(frame.left)) > 5
    assert near_green(detect(frame.left, DetectorConfig(reject_green=False))) < 1


def test_filters_and_blob_cap() -> None:
    frame = next(render_frames(get_scenario("clutter"), RIG, seed=1, frames=1))
    everything = detect(frame.left)
    assert everything.area.max() > 300  # the sun
    no_sun = detect(frame.left, DetectorConfig(max_area=300))
    assert len(no_sun) == len(everything) - 1
    assert len(detect(frame.left, DetectorConfig(max_blobs=2))) == 2


def test_background_and_noise_estimates() -> None:
    rng = np.random.default_rng(0)
    image = np.clip(rng.normal(20.0, 4.0, (480, 640)), 0, 255).astype(np.uint8)
    background, noise = background_and_noise(image)
    assert abs(background - 20) <= 1 and abs(noise - 4.0) < 0.5


def test_empty_frame_gives_no_blobs() -> None:
    assert len(detect(np.zeros((480, 640), np.uint8))) == 0
