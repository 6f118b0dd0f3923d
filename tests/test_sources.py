"""Recorded stereo input (contracts.md): folders with or without stamps, a video, and the mismatches refused."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mmtrack.errors import InputFileError, SourceError
from mmtrack.io.sources import StereoSource, VideoSource, read_stamps


def _folders(tmp_path: Path, left: int, right: int) -> tuple[Path, Path]:
    for side, count in (("left", left), ("right", right)):
        (tmp_path / side).mkdir()
        for k in range(count):
            image = np.full((48, 64), 10 * k, np.uint8)
            cv2.imwrite(str(tmp_path / side / f"{k:04d}.png"), image)
    return tmp_path / "left", tmp_path / "right"


def test_folders_pair_by_name_order_and_take_times_from_the_stamps(tmp_path: Path) -> None:
    left, right = _folders(tmp_path, 4, 4)
    (tmp_path / "stamps.csv").write_text("frame,t\n0,1.0\n1,1.02\n2,1.05\n3,1.09\n")
    frames = list(StereoSource(left, right, stamps=tmp_path / "stamps.csv"))
    assert [f.t for f in frames] == [1.0, 1.02, 1.05, 1.09]
    assert [int(f.left[0, 0]) for f in frames] == [0, 10, 20, 30] and np.array_equal(frames[2].left, frames[2].right)
    assert [f.t for f in StereoSource(left, right, fps=50.0)] == pytest.approx([0.0, 0.02, 0.04, 0.06])


def test_mismatches_are_refused_in_one_line(tmp_path: Path) -> None:
    left, right = _folders(tmp_path, 4, 3)
    with pytest.raises(SourceError, match="has 4 frames but .* has 3"):
        StereoSource(left, right, fps=30.0)
    (tmp_path / "bad.csv").write_text("frame,t\n0,1.0\n1,0.5\n")
    with pytest.raises(InputFileError, match="does not increase"):
        read_stamps(tmp_path / "bad.csv")
    with pytest.raises(SourceError, match="fps must be a positive finite frame rate"):
        StereoSource(left, left, fps=float("nan"))


def test_a_video_is_read_with_its_frame_rate(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (64, 48), isColor=False)
    for k in range(5):
        writer.write(np.full((48, 64), 40 * k, np.uint8))
    writer.release()
    video = VideoSource(path)
    assert video.fps == pytest.approx(25.0) and video.count == 5
    assert len(list(video.frames())) == 5
