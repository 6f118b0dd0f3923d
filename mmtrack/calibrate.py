"""Stereo calibration from chessboard or ChArUco image pairs, and printable boards.

The procedure is OpenCV's: find the board in every pair, refine corners to
sub-pixel, calibrate each camera alone (a good starting point), then refine
everything jointly with ``cv2.stereoCalibrateExtended``. The third radial
coefficient k3 is held at zero: with the few, mostly fronto-parallel views a
calibration session gives, k3 trades off against k1/k2 and extrapolates badly
toward the image corners.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.io.files import read_image
from mmtrack.io.rig_files import rig_from_arrays
from mmtrack.rig import StereoRig

#: ArUco dictionaries by the names OpenCV gives them
ARUCO_DICTIONARIES = {
    name[len("DICT_"):]: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")
}

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
_STEREO_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-9)
MIN_CHARUCO_CORNERS = 6  # fewer common corners do not constrain a board pose well


@dataclass(frozen=True)
class Board:
    """A calibration target.

    Attributes:
        kind: ``"chessboard"`` or ``"charuco"``.
        cols, rows: for a chessboard the *inner corners* per row and column (what
            ``cv2.findChessboardCorners`` takes); for ChArUco the *squares*.
        square: side of one square, metres.
        marker: ArUco marker side, metres (ChArUco only).
        dictionary: ArUco dictionary name, e.g. ``"4X4_50"`` (ChArUco only).
    """

    kind: str
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = "4X4_50"

    @staticmethod
    def parse_size(text: str) -> tuple[int, int]:
        try:
            cols, rows = (int(part) for part in text.lower().split("x"))
        except ValueError:
            raise MmtrackError(f"a board size must be COLSxROWS, e.g. 9x6, got {text!r}") from None
        if cols < 2 or rows < 2:
            raise MmtrackError(f"a board needs at least 2x2, got {text!r}")
        return cols, rows

    def __post_init__(self) -> None:
        if self.square <= 0:
            raise MmtrackError(f"the board's square must be positive metres, got {self.square}")
        if self.kind == "charuco":
            if self.dictionary not in ARUCO_DICTIONARIES:
                raise MmtrackError(
                    f"unknown ArUco dictionary {self.dictionary!r}; e.g. 4X4_50, 5X5_100, APRILTAG_36h11"
                )
            if not 0 < self.marker < self.square:
                raise MmtrackError(f"a ChArUco marker must be positive and below the square, got {self.marker}")

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, dictionary)

    def chessboard_points(self) -> np.ndarray:
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        return np.hstack([grid * self.square, np.zeros((len(grid), 1))]).astype(np.float32)


@dataclass
class BoardView:
    """The board as found in one image: matching object and image points."""

    object_points: np.ndarray  # (N, 3) float32, board frame, metres
    image_points: np.ndarray  # (N, 2) float32, pixels
    ids: np.ndarray  # (N,) corner ids (chessboard: 0..N-1)


def _read_grey(path: Path) -> np.ndarray:
    return read_image(path, cv2.IMREAD_GRAYSCALE)


class BoardFinder:
    """Finds one kind of board in grey images (the detector is built once)."""

    def __init__(self, board: Board) -> None:
        self.board = board
        if board.kind == "charuco":
            self._charuco = board.charuco_board()
            self._detector = cv2.aruco.CharucoDetector(self._charuco)
            self._corners = np.asarray(self._charuco.getChessboardCorners(), dtype=np.float32)

    def find(self, grey: np.ndarray) -> BoardView | None:
        if self.board.kind == "chessboard":
            size = (self.board.cols, self.board.rows)
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            found, corners = cv2.findChessboardCorners(grey, size, flags=flags)
            if not found:
                return None
            corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), _SUBPIX_CRITERIA)
            return BoardView(self.board.chessboard_points(), corners.reshape(-1, 2), np.arange(len(corners)))
        corners, ids, _, _ = self._detector.detectBoard(grey)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        ids = np.asarray(ids, dtype=np.int64).ravel()
        # CharucoDetector already refines corners from the surrounding markers;
        # a cornerSubPix pass on the saddle points sharpens them further.
        corners = cv2.cornerSubPix(grey, corners.astype(np.float32), (5, 5), (-1, -1), _SUBPIX_CRITERIA)
        return BoardView(self._corners[ids], corners.reshape(-1, 2), ids)


def _common(left: BoardView, right: BoardView) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    common, li, ri = np.intersect1d(left.ids, right.ids, return_indices=True)
    if len(common) < MIN_CHARUCO_CORNERS:
        return None
    return left.object_points[li], left.image_points[li], right.image_points[ri]


@dataclass
class CalibrationResult:
    """What a stereo calibration found, with its quality figures."""

    rig: StereoRig
    rms: float  # stereo RMS reprojection error, px
    rms_left: float  # mono RMS, px
    rms_right: float
    pairs: list[tuple[str, str]]  # all pairs tried
    found: list[tuple[bool, bool]]  # board found in (left, right) per pair
    used: list[int]  # indices of pairs that entered the calibration
    per_view_error: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (len(used), 2) px

    def summary(self) -> str:
        lines = []
        view = {index: k for k, index in enumerate(self.used)}
        for index, ((left, right), (found_l, found_r)) in enumerate(zip(self.pairs, self.found, strict=True)):
            name = f"{Path(left).name} / {Path(right).name}"
            if index in view:
                err_l, err_r = self.per_view_error[view[index]]
                lines.append(f"  {name}: found in both, error {err_l:.3f} / {err_r:.3f} px")
            else:
                where = "left" if not found_l else "right" if not found_r else "too few common corners in"
                lines.append(f"  {name}: not found in {where} image, dropped")
        lines.append(f"pairs used: {len(self.used)} of {len(self.pairs)}")
        lines.append(f"mono RMS: left {self.rms_left:.3f} px, right {self.rms_right:.3f} px")
        lines.append(f"stereo RMS reprojection error: {self.rms:.3f} px")
        lines.append(f"baseline: {self.rig.baseline:.4f} m  (T = {np.array2string(self.rig.T, precision=4)})")
        return "\n".join(lines)


def calibrate_stereo(pairs: Sequence[tuple[str | Path, str | Path]], board: Board) -> CalibrationResult:
    """Calibrate a stereo rig from image pairs of a board (left, right)."""
    finder = BoardFinder(board)
    object_points, left_points, right_points = [], [], []
    found, used = [], []
    image_size: tuple[int, int] | None = None
    for index, (left_path, right_path) in enumerate(pairs):
        grey_l, grey_r = _read_grey(Path(left_path)), _read_grey(Path(right_path))
        size = (grey_l.shape[1], grey_l.shape[0])
        if grey_r.shape != grey_l.shape:
            raise InputFileError(
                right_path, f"image size {grey_r.shape[::-1]} differs from {Path(left_path).name}'s {size}"
            )
        if image_size is None:
            image_size = size
        elif size != image_size:
            raise InputFileError(left_path, f"image size {size} differs from the first pair's {image_size}")
        view_l, view_r = finder.find(grey_l), finder.find(grey_r)
        found.append((view_l is not None, view_r is not None))
        if view_l is None or view_r is None:
            continue
        common = _common(view_l, view_r)
        if common is None:
            found[-1] = (True, True)
            continue
        object_points.append(common[0])
        left_points.append(common[1])
        right_points.append(common[2])
        used.append(index)
    if len(used) < 3 or image_size is None:
        raise MmtrackError(f"the board was found in both images of only {len(used)} pair(s); at least 3 are needed")
    mono_flags = cv2.CALIB_FIX_K3
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(object_points, left_points, image_size, None, None, flags=mono_flags)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(object_points, right_points, image_size, None, None, flags=mono_flags)
    stereo_flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    rms, K1, D1, K2, D2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        object_points, left_points, right_points, K1, D1, K2, D2, image_size, np.eye(3), np.zeros((3, 1)),
        flags=stereo_flags, criteria=_STEREO_CRITERIA,
    )
    rig = rig_from_arrays("calibration", image_size, K1, D1.ravel(), K2, D2.ravel(), R, T.ravel())
    return CalibrationResult(
        rig=rig, rms=float(rms), rms_left=float(rms_l), rms_right=float(rms_r),
        pairs=[(str(a), str(b)) for a, b in pairs], found=found, used=used,
        per_view_error=np.asarray(per_view).reshape(-1, 2),
    )


def render_board(board: Board, dpi: float = 300.0, margin_m: float = 0.01) -> np.ndarray:
    """A printable grey image of the board at ``dpi`` with a white margin.

    For a chessboard of ``cols x rows`` inner corners the image has
    ``(cols + 1) x (rows + 1)`` squares.
    """
    px_per_m = dpi / 0.0254
    square_px = board.square * px_per_m
    margin_px = int(round(margin_m * px_per_m))
    squares = (board.cols + 1, board.rows + 1) if board.kind == "chessboard" else (board.cols, board.rows)
    width = int(round(squares[0] * square_px))
    height = int(round(squares[1] * square_px))
    if board.kind == "charuco":
        inner = board.charuco_board().generateImage((width, height), marginSize=0, borderBits=1)
    else:
        edges_x = np.round(np.arange(squares[0] + 1) * square_px).astype(int)
        edges_y = np.round(np.arange(squares[1] + 1) * square_px).astype(int)
        inner = np.full((height, width), 255, np.uint8)
        for i in range(squares[0]):
            for j in range(squares[1]):
                if (i + j) % 2 == 0:
                    inner[edges_y[j] : edges_y[j + 1], edges_x[i] : edges_x[i + 1]] = 0
    return cv2.copyMakeBorder(inner, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
