"""The per-frame front end on generated scenes: each stage's output feeds the next, and the body comes out where
the truth is, to within the per-frame fit's own covariance."""

from __future__ import annotations

import numpy as np
import pytest

from mmtrack.config import TrackerConfig
from mmtrack.eval.metrics import pose_error
from mmtrack.pipeline import FramePipeline
from mmtrack.sim.generalization import generate_scene
from mmtrack.sim.record import render_frames


@pytest.mark.parametrize("seed", [1, 4, 9])
def test_the_stages_chain_and_find_every_body(seed: int) -> None:
    scene = generate_scene(seed, frames=3)
    pipeline = FramePipeline(scene.rig, scene.bodies, TrackerConfig())
    frame = next(iter(render_frames(scene, scene.rig, seed=seed)))
    blobs_left, blobs_right = pipeline.detect(frame.left, frame.right)
    matches, points = pipeline.stereo(blobs_left, blobs_right)
    assert len(points) <= len(matches.uv_left) <= min(len(blobs_left), len(blobs_right))
    measurement = pipeline.process(frame.left, frame.right, frame.t)
    assert len(measurement.blobs_left) == len(blobs_left) and len(measurement.points) == len(points)
    for body in scene.bodies:
        if scene.visibility(body.name, frame.t).both < 3:
            continue
        found = measurement.body(body.name)
        assert found is not None, f"{scene.name}: {body.name} not found"
        error = pose_error(found.fitted.t, found.fitted.R, frame.truth[body.name])
        # a 6-dof Mahalanobis distance past chi2(6, 1 - 1e-6) = 38.0 would be a wrong pose, not noise
        assert error @ np.linalg.solve(found.fitted.covariance, error) < 38.0
