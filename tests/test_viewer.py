"""The rerun viewer without a display: the log is saved as .rrd and read back with rerun's own reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from mmtrack.cli import main
from mmtrack.io.poses import read_pose_csv
from mmtrack.sim.record import write_recording
from mmtrack.sim.testbed import get_scenario
from mmtrack.viewer import covariance_ellipsoid

FRAMES = 8


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_recording(get_scenario("two-bodies"), tmp_path_factory.mktemp("view") / "rec", seed=6,
                           frames=FRAMES, rgb=False)


def _inputs(recording: Path) -> list[str]:
    return ["--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"), "--left",
            str(recording / "left"), "--right", str(recording / "right"), "--stamps", str(recording / "stamps.csv")]


def _column(path: Path, entity: str, column: str) -> tuple[list[float], list]:
    times, values = [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "capture" in names:
            times += list(np.asarray(batch.column(names.index("capture")).cast("int64")) * 1e-9)
        values += batch.column(names.index(column)).to_pylist()
    return times, values


def test_track_view_saves_every_stage_and_the_poses_it_wrote(recording: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out, log = tmp_path / "poses.csv", tmp_path / "run.rrd"
    assert main(["track", *_inputs(recording), "--out", str(out), "--view", str(log)]) == 0
    entities = {chunk.entity_path for chunk in RrdReader(log).stream()}
    for side in ("left", "right"):
        for stage in ("image", "threshold", "blobs", "centroids", "pairs"):
            assert f"/{side}/{stage}" in entities
    poses = read_pose_csv(out)
    for body in ("plate", "wand"):
        assert {f"/world/bodies/{body}", f"/world/bodies/{body}/markers", f"/world/covariance/{body}",
                f"/world/trajectories/{body}"} <= entities
        times, translations = _column(log, f"/world/bodies/{body}", "Transform3D:translation")
        assert len(translations) == FRAMES
        np.testing.assert_allclose(times, poses[body].t, atol=1e-9)  # on the frames' own clock
        np.testing.assert_allclose([np.ravel(v) for v in translations], poses[body].position, rtol=1e-6, atol=1e-7)
    assert "/world/markers" in entities  # the frames identified by triangulation


def test_view_without_a_display_or_a_name_saves_mmtrack_rrd(recording: Path, tmp_path: Path, monkeypatch,
                                                              capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["view", *_inputs(recording)]) == 0
    assert "--view mmtrack.rrd" in capsys.readouterr().out
    _, images = _column(tmp_path / "mmtrack.rrd", "/left/image", "Image:buffer")
    assert len(images) == FRAMES


def test_covariance_ellipsoid_axes_are_the_sigmas() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.normal(size=(3, 3))
        covariance = A @ A.T + 1e-6 * np.eye(3)
        half_sizes, quaternion = covariance_ellipsoid(covariance, sigmas=1.0)
        from scipy.spatial.transform import Rotation

        R = Rotation.from_quat(quaternion).as_matrix()
        np.testing.assert_allclose(R @ np.diag(half_sizes**2) @ R.T, covariance, rtol=1e-9, atol=1e-12)
