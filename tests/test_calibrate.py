from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmtrack.calibrate import Board, BoardFinder, calibrate_stereo, render_board
from mmtrack.errors import MmtrackError
from mmtrack.io.rig_files import load_rig
from tests.conftest import shared_data


def _opencv_pairs() -> list[tuple[Path, Path]]:
    folder = shared_data("opencv-stereo")
    lefts = sorted(folder.glob("left[0-9][0-9].jpg"))
    return [(left, folder / left.name.replace("left", "right")) for left in lefts]


def check_opencv_stereo(rig, rms: float) -> None:
    # OpenCV's sample: 30 mm squares, Bouguet's reference T = (-99.80, 1.12, 0.05) mm, fx ~ 536
    assert abs(rig.baseline - 0.1000) <= 0.0015
    assert abs(rig.left.K[0, 0] - 536.0) <= 4.0
    assert rms < 0.5


def test_opencv_stereo_calibration() -> None:
    pairs = _opencv_pairs()
    result = calibrate_stereo(pairs, Board("chessboard", 9, 6, 0.030))
    assert len(result.used) == len(pairs) == 13
    assert all(left and right for left, right in result.found)
    check_opencv_stereo(result.rig, result.rms)
    assert result.per_view_error.shape == (13, 2)


def test_opencv_stereo_calibration_from_cli(tmp_path: Path) -> None:
    folder = shared_data("opencv-stereo")
    out = tmp_path / "rig.yaml"
    proc = subprocess.run(
        [sys.executable, "-m", "mmtrack.cli", "calibrate", "--left", str(folder / "left*.jpg"),
         "--right", str(folder / "right*.jpg"), "--board", "9x6", "--square", "0.03", "--out", str(out)],
        capture_output=True, text=True, check=True,
    )
    assert "stereo RMS reprojection error" in proc.stdout and "baseline: 0.10" in proc.stdout
    rig = load_rig(out)
    rms = float(proc.stdout.split("stereo RMS reprojection error:")[1].split("px")[0])
    check_opencv_stereo(rig, rms)


def test_pairs_without_the_board_are_dropped(tmp_path: Path) -> None:
    pairs = _opencv_pairs()[:5]
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    result = calibrate_stereo([*pairs, (pairs[0][0], blank)], Board("chessboard", 9, 6, 0.030))
    assert result.found[-1] == (True, False)
    assert 5 not in result.used and len(result.used) == 5
    assert "not found in right image, dropped" in result.summary()


def test_chessboard_png_is_found_with_its_corners() -> None:
    board = Board("chessboard", 9, 6, 0.02)
    image = render_board(board, dpi=100, margin_m=0.01)
    view = BoardFinder(board).find(image)
    assert view is not None and len(view.image_points) == 54
    px_per_square = 0.02 * 100 / 0.0254
    # square edges sit on whole pixels, each within half a pixel of its true place
    span = np.linalg.norm(view.image_points[8] - view.image_points[0])
    assert abs(span - 8 * px_per_square) < 1.0


def test_charuco_board_renders_and_is_detected() -> None:
    board = Board("charuco", 7, 5, 0.03, marker=0.022, dictionary="4X4_50")
    image = render_board(board, dpi=150, margin_m=0.01)
    # a mild perspective warp, as a camera would see it
    h, w = image.shape
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = np.float32([[30, 20], [w - 10, 40], [w - 40, h - 10], [10, h - 30]])
    warped = cv2.warpPerspective(image, cv2.getPerspectiveTransform(src, dst), (w, h), borderValue=255)
    view = BoardFinder(board).find(warped)
    assert view is not None
    assert len(view.ids) == (7 - 1) * (5 - 1)


def test_charuco_stereo_calibration_on_synthetic_views(tmp_path: Path) -> None:
    """Project a ChArUco board into a known rig from several poses and recover the rig."""
    from tests.conftest import make_rig

    truth = make_rig(distortion=False)
    board = Board("charuco", 7, 5, 0.04, marker=0.03, dictionary="4X4_50")
    image = render_board(board, dpi=300, margin_m=0.0)
    h, w = image.shape
    px_per_m = 300 / 0.0254
    corners_board = np.float32([[0, 0], [w, 0], [w, h], [0, h]]) / px_per_m
    rng = np.random.default_rng(3)
    pairs = []
    tmp = tmp_path
    for k in range(8):
        rvec = rng.normal(0, 0.25, 3)
        R, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.15, 0.0), rng.uniform(0.45, 0.7)])
        corners_3d = np.hstack([corners_board, np.zeros((4, 1))]) @ R.T + t
        names = []
        for side, uv in zip(("l", "r"), truth.project(corners_3d), strict=True):
            H = cv2.getPerspectiveTransform(np.float32([[0, 0], [w, 0], [w, h], [0, h]]), uv.astype(np.float32))
            view = cv2.warpPerspective(image, H, (640, 480), flags=cv2.INTER_AREA, borderValue=255)
            name = tmp / f"{side}{k}.png"
            cv2.imwrite(str(name), view)
            names.append(name)
        pairs.append(tuple(names))
    result = calibrate_stereo(pairs, board)
    assert len(result.used) >= 6
    assert result.rms < 0.5
    assert abs(result.rig.baseline - truth.baseline) < 0.003


def test_board_size_errors() -> None:
    with pytest.raises(MmtrackError, match="COLSxROWS"):
        Board.parse_size("nine-by-six")
    with pytest.raises(MmtrackError, match="ChArUco marker must be positive and below the square"):
        Board("charuco", 7, 5, 0.03, marker=0.05)
    with pytest.raises(MmtrackError, match="dictionary"):
        Board("charuco", 7, 5, 0.03, marker=0.02, dictionary="NOPE")
