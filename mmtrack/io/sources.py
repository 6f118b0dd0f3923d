"""Stereo input: video files, image folders or globs, with optional stamps.

Each of ``--left``/``--right`` is a video file (anything OpenCV reads), a folder
of images (taken in name order) or a quoted glob. Times come from a stamps CSV
(``frame,t``, mid-exposure seconds) or from ``frame / fps``.
"""

from __future__ import annotations

import glob
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import chain, islice
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from mmtrack.errors import InputFileError, SourceError, hint
from mmtrack.io.files import read_csv_rows, read_image
from mmtrack.io.pairing import PairingStats, frame_period, pair_by_stamp

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}


def list_images(spec: str | Path) -> list[Path]:
    """The image files a folder or a glob names, in name order."""
    spec = str(spec)
    path = Path(spec)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputFileError(path, "folder holds no images")
        return files
    if any(ch in spec for ch in "*?["):
        files = sorted(Path(p) for p in glob.glob(spec) if Path(p).suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputFileError(spec, "glob matches no images")
        return files
    if not path.exists():
        raise InputFileError(path, "no such file or folder")
    raise InputFileError(path, "expected a folder of images or a glob")


class FrameSource(Protocol):
    """One camera's frames, in order (an image folder or glob, a video, a bag topic: :func:`open_source`).

    ``fps`` and ``count`` are None where the source does not know them.
    """

    name: str
    fps: float | None
    count: int | None
    has_stamps: bool  # True where each frame carries its own time (ROS bags)

    def frames(self) -> Iterator[np.ndarray]: ...

    def timed_frames(self) -> Iterator[tuple[float | None, np.ndarray]]:
        """Frames with the source's own time stamps, where it has them (ROS bags), else None."""
        ...


class _UnstampedSource:
    """A source whose frames carry no time of their own (files)."""

    name: str
    fps: float | None = None
    count: int | None = None
    has_stamps = False

    def frames(self) -> Iterator[np.ndarray]:  # pragma: no cover - each source defines it
        raise NotImplementedError

    def timed_frames(self) -> Iterator[tuple[float | None, np.ndarray]]:
        for frame in self.frames():
            yield None, frame


class ImageFolderSource(_UnstampedSource):
    def __init__(self, spec: str | Path) -> None:
        self.files = list_images(spec)
        self.name = str(spec)
        self.count = len(self.files)

    def frames(self) -> Iterator[np.ndarray]:
        for path in self.files:
            yield read_image(path)


class VideoSource(_UnstampedSource):
    def __init__(self, path: str | Path) -> None:
        self.name = str(path)
        capture = cv2.VideoCapture(self.name)
        ok = capture.isOpened() and capture.read()[0]
        if not ok:
            capture.release()
            raise InputFileError(path, "cannot read as a video (empty or not a format OpenCV reads)")
        fps = capture.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and fps > 0 else None
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        self.count = count if count > 0 else None
        capture.release()

    def frames(self) -> Iterator[np.ndarray]:
        capture = cv2.VideoCapture(self.name)
        try:
            while True:
                ok, frame = capture.read()
                if not ok:
                    return
                yield frame
        finally:
            capture.release()


def _stamped(source: FrameSource) -> Iterator[tuple[float, np.ndarray]]:
    """The frames of a source that stamps each of them (``has_stamps``), with their stamps."""
    for t, frame in source.timed_frames():
        if t is None:
            raise SourceError(f"{source.name}: a frame without a stamp, in a source that stamps its frames")
        yield t, frame


def open_source(spec: str | Path) -> FrameSource:
    from mmtrack.io.rosbag import BagImageSource, split_bag_topic

    bag_topic = split_bag_topic(str(spec))
    if bag_topic is not None:
        return BagImageSource(*bag_topic)
    path = Path(str(spec))
    if path.is_dir() and (path / "metadata.yaml").exists():
        raise InputFileError(path, "is a ROS 2 bag: name the image topic too, as BAG:/topic")
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise InputFileError(path, "a single image is not a sequence; give its folder or a glob")
        return VideoSource(path)
    return ImageFolderSource(spec)


def read_stamps(path: str | Path) -> np.ndarray:
    """Read a stamps CSV (header ``frame,t``): returns times indexed by frame."""
    path = Path(path)
    rows = read_csv_rows(path)
    if not rows:
        raise InputFileError(path, "empty; expected a header 'frame,t' and one row per frame")
    header = [cell.strip() for cell in rows[0]]
    if "frame" not in header or "t" not in header:
        raise InputFileError(path, f"header must name columns 'frame' and 't', got {','.join(header)}")
    i_frame, i_t = header.index("frame"), header.index("t")
    times: list[float] = []
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        try:
            frame, t = int(row[i_frame]), float(row[i_t])
        except (ValueError, IndexError):
            raise InputFileError(path, f"line {line}: expected an integer frame and a time, got {row}") from None
        if frame != len(times):
            raise InputFileError(path, f"line {line}: frame {frame} out of order (expected {len(times)})")
        if not np.isfinite(t) or (times and t <= times[-1]):
            raise InputFileError(path, f"line {line}: time {t} does not increase")
        times.append(t)
    if not times:
        raise InputFileError(path, "no rows after the header")
    return np.asarray(times)


@dataclass(frozen=True)
class StereoFrame:
    index: int
    t: float
    left: np.ndarray
    right: np.ndarray


class StereoSource:
    """Left and right frames in lock step, with their mid-exposure times.

    Sources whose frames carry their own stamps (ROS bags) are paired by
    stamp, within ``pair_window`` frame periods (:mod:`mmtrack.io.pairing`),
    and ``pairing`` counts what had no partner; the others by order.

    Mismatches are user errors: for image folders they are found before any
    frame is yielded; for videos as soon as one ends before the other.
    """

    def __init__(
        self, left: str | Path, right: str | Path, stamps: str | Path | None = None, fps: float | None = None,
        pair_window: float = 0.5,
    ) -> None:
        if str(left) == str(right) or (Path(str(left).split(":")[0]).exists()
                                       and Path(str(left)).resolve() == Path(str(right)).resolve()):
            hint(left, "left and right are the same source: every marker will sit at zero disparity")
        self.left = open_source(left)
        self.right = open_source(right)
        self.pair_window = pair_window
        self.pairing = PairingStats()  # what pairing by stamp dropped (bags)
        self.stamps = read_stamps(stamps) if stamps is not None else None
        self.stamps_name = str(stamps) if stamps is not None else ""
        both_known = self.left.count is not None and self.right.count is not None
        folders = isinstance(self.left, ImageFolderSource) and isinstance(self.right, ImageFolderSource)
        if folders and both_known and self.left.count != self.right.count:
            raise SourceError(
                f"{self.left.name} has {self.left.count} frames but {self.right.name} has {self.right.count}"
            )
        if stamps is not None and self.stamps is not None and folders and len(self.stamps) != self.left.count:
            raise InputFileError(stamps, f"{len(self.stamps)} rows but the image folders hold {self.left.count} frames")
        if fps is not None and not (np.isfinite(fps) and fps > 0):
            raise SourceError(f"fps must be a positive finite frame rate, got {fps}")
        self.fps = fps or self.left.fps or self.right.fps
        if self.stamps is None and self.fps is None and not self.left.has_stamps:
            raise SourceError(f"{self.left.name}: no frame rate known; give a frame rate (fps) or a stamps file")

    @property
    def count(self) -> int | None:
        return self.left.count

    #: left frames read ahead to learn the frame period when no --fps is given
    PERIOD_LOOKAHEAD = 16

    def _paired_by_stamp(self) -> Iterator[StereoFrame]:
        """Frames whose own stamps (ROS bag headers) agree within ``pair_window`` periods; the rest dropped.

        A frame lost on one topic then costs that frame, not every later pair.
        """
        lefts = _stamped(self.left)
        ahead = list(islice(lefts, self.PERIOD_LOOKAHEAD))
        period = 1.0 / self.fps if self.fps else frame_period(t for t, _ in ahead)
        if period is None:
            period = np.inf  # one frame: anything pairs with it
        pairs = pair_by_stamp(chain(ahead, lefts), _stamped(self.right), self.pair_window * period,
                              self.pairing)
        for index, (t, left, right, _, _) in enumerate(pairs):
            yield StereoFrame(index, t, left, right)

    def time_of(self, index: int) -> float:
        if self.stamps is None:
            return index / float(self.fps)  # type: ignore[arg-type]
        if index >= len(self.stamps):
            raise InputFileError(self.stamps_name, f"has {len(self.stamps)} rows but the input has more frames")
        return float(self.stamps[index])

    def __iter__(self) -> Iterator[StereoFrame]:
        if self.left.has_stamps and self.right.has_stamps and self.stamps is None:
            yield from self._paired_by_stamp()
            return
        right_frames = self.right.frames()
        index = -1
        for index, (stamp, left) in enumerate(self.left.timed_frames()):
            right = next(right_frames, None)
            if right is None:
                raise SourceError(f"{self.right.name} ended after {index} frames, before {self.left.name}")
            t = stamp if stamp is not None and self.stamps is None else self.time_of(index)
            yield StereoFrame(index, t, left, right)
        if next(right_frames, None) is not None:
            raise SourceError(f"{self.left.name} ended after {index + 1} frames, before {self.right.name}")
        if self.stamps is not None and len(self.stamps) != index + 1:
            raise InputFileError(self.stamps_name, f"{len(self.stamps)} rows but the input has {index + 1} frames")
