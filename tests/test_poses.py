"""The pose files (contracts.md): what is written is read back, in the contract's columns and conventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mmtrack.estimate import estimate_from_pose
from mmtrack.io.poses import CSV_COLUMNS, PoseSink, read_pose_csv, read_tum

RNG = np.random.default_rng(21)


def _stream(bodies: list[str], frames: int) -> list[list]:
    out = []
    for k in range(frames):
        frame = []
        for body in bodies:
            A = RNG.normal(size=(6, 6)) * 1e-3
            R = Rotation.random(random_state=k).as_matrix()
            frame.append(estimate_from_pose(body, 0.1 * k + 1e-7 * RNG.random(), R, RNG.normal(size=3), A @ A.T,
                                            bool(k % 3), np.arange(3), "filtered"))
        out.append(frame)
    return out


def test_csv_round_trip_with_covariances(tmp_path: Path) -> None:
    stream = _stream(["plate", "wand"], 7)
    with PoseSink(tmp_path / "poses.csv", ["plate", "wand"]) as sink:
        for frame in stream:
            sink.write(frame)
    assert (tmp_path / "poses.csv").read_text().splitlines()[0] == ",".join(CSV_COLUMNS)
    tracks = read_pose_csv(tmp_path / "poses.csv")
    for body in ("plate", "wand"):
        written = [e for frame in stream for e in frame if e.body == body]
        track = tracks[body]
        assert np.array_equal(track.t, [e.t for e in written])  # repr: the stamps come back to the bit
        assert np.allclose(track.position, [e.position for e in written], atol=1e-12)
        assert np.allclose(track.quaternion, [e.quaternion for e in written], atol=1e-12)
        assert np.array_equal(track.valid, [e.valid for e in written])
        assert np.allclose(track.covariance, [e.covariance for e in written], atol=1e-15)


def test_tum_writes_a_file_per_body_with_only_valid_poses(tmp_path: Path) -> None:
    stream = _stream(["plate", "wand"], 6)
    with PoseSink(tmp_path / "run.tum", ["plate", "wand"]) as sink:
        for frame in stream:
            sink.write(frame)
    for body in ("plate", "wand"):
        track = read_tum(sink.tum_path(body), body)
        valid = [e for frame in stream for e in frame if e.body == body and e.valid]
        assert np.allclose(track.t, [e.t for e in valid]) and np.allclose(track.position, [e.position for e in valid])
        assert np.allclose(track.quaternion, [e.quaternion for e in valid])


def test_the_registry_picks_the_format_by_name_or_by_ending(tmp_path: Path) -> None:
    import pytest

    from mmtrack.errors import MmtrackError
    from mmtrack.io.pose_formats import format_of, open_pose_writer

    assert [format_of(p).name for p in ("a.csv", "a.TUM", "run.bag", "poses", "-")] == ["csv", "tum", "rosbag",
                                                                                       "csv", "csv"]
    assert format_of("a.csv", "tum").name == "tum"
    with pytest.raises(MmtrackError, match="unknown pose format 'xml'; one of csv, tum, rosbag"):
        format_of("a.csv", "xml")
    writer = open_pose_writer(tmp_path / "p.tum", ["plate"])
    writer.write(_stream(["plate"], 2)[1])
    writer.close()
    assert len(read_tum(tmp_path / "p.tum", "plate").t) == 1
