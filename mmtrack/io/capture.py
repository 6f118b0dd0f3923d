"""Live stereo capture: two cameras (or one side-by-side device) in, stamped stereo pairs out.

``--left /dev/video0 --right /dev/video2`` (or camera indices ``0`` and ``2``), or
``--stereo /dev/video0`` for a device that delivers both views side by side.
Each camera is read by its own thread into a small queue (``camera.queue``
frames; when it is full the oldest frame goes and is counted: the tracker
always gets the newest). Every frame is stamped when it is captured: with the
driver's timestamp where the backend gives one (V4L2's buffer time, on the
monotonic clock), else the monotonic clock when the frame arrived minus half
the exposure, so that the stamp is the exposure's middle as the tracker
expects. Left and right are paired by nearest stamp within
``camera.pair_window`` frame periods (:mod:`mmtrack.io.pairing`); frames
without a partner are dropped and counted.

The settings of the ``camera:`` section are applied through OpenCV's V4L2
backend and read back; one warning line names every setting a device did not
take. ``play:FOLDER`` is a camera double that plays one side of a recording at
its real rate (for trying a set-up without cameras, and for the tests and
``mmtrack bench --live``).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from mmtrack.config import CameraConfig
from mmtrack.errors import InputFileError, SourceError, hint
from mmtrack.io.files import read_image
from mmtrack.io.pairing import PairingStats, pair_by_stamp
from mmtrack.io.sources import StereoFrame, list_images, read_stamps

PLAY_PREFIX = "play:"


def is_live(spec: str | None) -> bool:
    """A camera rather than a recording: a device node, a camera index, or a played recording."""
    if spec is None:
        return False
    spec = str(spec)
    return spec.isdigit() or spec.startswith("/dev/") or spec.startswith(PLAY_PREFIX)


class Grabber(Protocol):
    """One camera: blocking reads of (image, driver stamp in seconds on the monotonic clock, or None)."""

    name: str

    def read(self) -> tuple[np.ndarray, float | None] | None:
        """The next frame, or None when the camera has stopped."""

    def close(self) -> None: ...


# --------------------------------------------------------------------------
# a real camera, through OpenCV
# --------------------------------------------------------------------------
#: V4L2's exposure_time_absolute counts in units of 100 microseconds
V4L2_EXPOSURE_UNIT_US = 100.0
#: V4L2_CID_EXPOSURE_AUTO's values, which OpenCV's V4L2 backend passes through
V4L2_EXPOSURE_MANUAL, V4L2_EXPOSURE_APERTURE_PRIORITY = 1, 3
#: a driver stamp further than this from the monotonic clock is on another clock, and not used
DRIVER_STAMP_SLACK_S = 1.0


def _fourcc_text(value: float) -> str:
    code = int(value)
    return "".join(chr((code >> 8 * i) & 0xFF) for i in range(4))


def camera_settings(config: CameraConfig, size: tuple[int, int]) -> list[tuple[str, int, float, str]]:
    """(name, OpenCV property, value, shown value) in the order they are applied: the format first."""
    settings = []
    if config.fourcc:
        settings.append(("fourcc", cv2.CAP_PROP_FOURCC, float(cv2.VideoWriter.fourcc(*config.fourcc)), config.fourcc))
    settings += [("width", cv2.CAP_PROP_FRAME_WIDTH, float(size[0]), str(size[0])),
                 ("height", cv2.CAP_PROP_FRAME_HEIGHT, float(size[1]), str(size[1])),
                 ("fps", cv2.CAP_PROP_FPS, config.fps, f"{config.fps:g}")]
    mode = V4L2_EXPOSURE_APERTURE_PRIORITY if config.auto_exposure else V4L2_EXPOSURE_MANUAL
    settings.append(("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, float(mode), str(config.auto_exposure).lower()))
    if not config.auto_exposure:
        settings.append(("exposure_us", cv2.CAP_PROP_EXPOSURE, config.exposure_us / V4L2_EXPOSURE_UNIT_US,
                         f"{config.exposure_us:g}"))
    settings.append(("gain", cv2.CAP_PROP_GAIN, config.gain, f"{config.gain:g}"))
    return settings


def apply_settings(capture, config: CameraConfig, size: tuple[int, int]) -> list[str]:
    """Set every camera setting, read each back; returns 'name value (reads X)' for those not taken."""
    refused = []
    settings = camera_settings(config, size)
    for _, prop, value, _ in settings:
        capture.set(prop, value)
    for name, prop, value, shown in settings:
        got = capture.get(prop)
        if name == "fourcc":
            ok, read = _fourcc_text(got) == config.fourcc, _fourcc_text(got)
        elif name == "exposure_us":
            ok, read = abs(got - value) <= 0.5, f"{got * V4L2_EXPOSURE_UNIT_US:g}"  # the device's own step
        else:
            ok, read = abs(got - value) <= 1e-3 * max(1.0, abs(value)), f"{got:g}"
        if not ok:
            refused.append(f"{name} {shown} (reads {read})")
    return refused


class OpenCVCamera:
    """A UVC camera through OpenCV's V4L2 backend, with the ``camera:`` settings applied and checked."""

    def __init__(self, device: str | int, config: CameraConfig, size: tuple[int, int],
                 open_capture: Callable[..., Any] = cv2.VideoCapture) -> None:
        self.name = str(device)
        target = int(device) if str(device).isdigit() else str(device)
        self.capture = open_capture(target, cv2.CAP_V4L2)
        if not self.capture.isOpened():
            raise SourceError(f"{self.name}: cannot open the camera (is it plugged in and not used by another "
                              "program? v4l2-ctl --list-devices lists them)")
        refused = apply_settings(self.capture, config, size)
        if refused:
            hint(self.name, "did not accept " + ", ".join(refused))

    def read(self) -> tuple[np.ndarray, float | None] | None:
        ok, image = self.capture.read()
        if not ok:
            return None
        driver_ms = self.capture.get(cv2.CAP_PROP_POS_MSEC)
        stamp = driver_ms * 1e-3 if driver_ms and abs(driver_ms * 1e-3 - time.monotonic()) < DRIVER_STAMP_SLACK_S \
            else None
        return image, stamp

    def close(self) -> None:
        self.capture.release()


# --------------------------------------------------------------------------
# a camera double: a recording played at its real rate
# --------------------------------------------------------------------------
class RecordingCamera:
    """Plays one side of a recording as a camera would deliver it, at the rate of its stamps.

    It sleeps until each frame is due (``start`` + the frame's time since the
    first), so a reader that falls behind loses frames as it would with a
    camera. Faults for tests: ``drop`` (frame numbers never delivered),
    ``jitter_s`` (Gaussian noise on the stamps), ``stop_after`` (the camera
    stops after that many frames), ``skip`` (it starts that many frames late:
    a desync), and ``driver_stamps=False`` (no driver stamp: the reader
    stamps on arrival).
    """

    def __init__(self, images: Sequence[np.ndarray], stamps: Sequence[float] | np.ndarray, *, name: str = "play",
                 start: float | None = None, drop: Sequence[int] = (), jitter_s: float = 0.0,
                 stop_after: int | None = None, skip: int = 0, driver_stamps: bool = True, seed: int = 0) -> None:
        if len(images) != len(stamps):
            raise ValueError(f"{len(images)} images but {len(stamps)} stamps")
        self.name = name
        self.images = list(images)
        self.stamps = np.asarray(stamps, dtype=np.float64)
        self.start = time.monotonic() if start is None else start
        self.drop = set(drop)
        self.jitter_s = jitter_s
        self.stop_after = stop_after
        self.driver_stamps = driver_stamps
        self.rng = np.random.default_rng(seed)
        self.next = skip
        self.delivered = 0
        self.delivered_frames: list[int] = []  # recording frame numbers, in delivery order

    @classmethod
    def from_folder(cls, folder: str | Path, fps: float, **faults) -> RecordingCamera:
        """One side of a recording folder (``left/``, with ``stamps.csv`` beside it, else ``fps``)."""
        folder = Path(folder)
        files = list_images(folder)
        stamps_file = folder.parent / "stamps.csv"
        stamps = read_stamps(stamps_file) if stamps_file.exists() else np.arange(len(files)) / fps
        if len(stamps) != len(files):
            raise InputFileError(stamps_file, f"{len(stamps)} rows but {folder} holds {len(files)} images")
        images = [read_image(path) for path in files]
        return cls(images, stamps, name=f"{PLAY_PREFIX}{folder}", **faults)

    def time_of(self, frame: int) -> float:
        return self.start + float(self.stamps[frame] - self.stamps[0])

    def read(self) -> tuple[np.ndarray, float | None] | None:
        while self.next in self.drop:
            self.next += 1
        if self.next >= len(self.images) or (self.stop_after is not None and self.delivered >= self.stop_after):
            return None
        frame = self.next
        self.next += 1
        due = self.time_of(frame)
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self.delivered += 1
        self.delivered_frames.append(frame)
        stamp = due + (self.rng.normal(0.0, self.jitter_s) if self.jitter_s else 0.0)
        return self.images[frame], (stamp if self.driver_stamps else None)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------
# one thread per camera, a bounded queue, stamps
# --------------------------------------------------------------------------
@dataclass
class CameraStats:
    name: str
    captured: int = 0
    dropped: int = 0  # pushed out of the full queue before the tracker took them
    stopped: str = ""  # why the stream ended early, if it did

    def summary(self) -> str:
        return f"{self.name}: {self.captured} captured, {self.dropped} dropped (queue full)" + \
            (f", {self.stopped}" if self.stopped else "")


class CameraStream:
    """Reads one camera in its own thread; iterating yields (stamp, image), the newest frames winning."""

    def __init__(self, grabber: Grabber, queue: int, exposure_s: float, stall_s: float) -> None:
        self.grabber = grabber
        self.exposure_s = exposure_s
        self.stall_s = stall_s
        self.frames: deque[tuple[float, np.ndarray]] = deque()
        self.queue = queue
        self.ready = threading.Condition()
        self.ended = False
        self.error: BaseException | None = None
        self.stats = CameraStats(grabber.name)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name=f"capture {grabber.name}", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                got = self.grabber.read()
                if got is None:
                    break
                image, driver_stamp = got
                stamp = driver_stamp if driver_stamp is not None else time.monotonic() - 0.5 * self.exposure_s
                with self.ready:
                    if len(self.frames) >= self.queue:
                        self.frames.popleft()
                        self.stats.dropped += 1
                    self.frames.append((stamp, image))
                    self.stats.captured += 1
                    self.ready.notify()
        except BaseException as exc:  # handed to the consumer, which raises it in the main thread
            self.error = exc
        finally:
            with self.ready:
                self.ended = True
                self.ready.notify()

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        while True:
            with self.ready:
                if not self.frames and not self.ended:
                    self.ready.wait_for(lambda: self.frames or self.ended, timeout=self.stall_s)
                if self.frames:
                    item = self.frames.popleft()
                elif self.ended:
                    if self.error is not None:
                        raise SourceError(f"{self.stats.name}: capture failed: {self.error}")
                    if not self._stop.is_set():
                        self.stats.stopped = f"stopped delivering after {self.stats.captured} frames"
                    return
                else:
                    self.stats.stopped = f"delivered nothing for {self.stall_s:g} s after {self.stats.captured} frames"
                    return
            yield item

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=max(2.0, 3 * self.stall_s))
        self.grabber.close()


@dataclass
class LiveStats:
    cameras: list[CameraStats] = field(default_factory=list)
    pairing: PairingStats = field(default_factory=PairingStats)

    def summary(self) -> str:
        return "; ".join([*(c.summary() for c in self.cameras), self.pairing.summary()])

    @property
    def lost(self) -> int:
        """Frames captured that never reached the tracker."""
        return sum(c.dropped for c in self.cameras) + self.pairing.unpaired_left + self.pairing.unpaired_right


class LiveStereoSource:
    """Stereo frames from two cameras (or one side-by-side device), paired by capture stamp.

    Iterates like :class:`~mmtrack.io.sources.StereoSource`: ``StereoFrame``
    with ``index`` counting the pairs delivered and ``t`` the pair's capture
    time (seconds on the monotonic clock). ``stats`` counts what was lost.
    """

    count = None
    has_stamps = True
    live = True

    def __init__(self, left: Grabber, right: Grabber | None, config: CameraConfig,
                 image_size: tuple[int, int]) -> None:
        self.config = config
        self.fps = config.fps
        self.image_size = image_size
        self.side_by_side = right is None
        stall_s = max(2.0, 10.0 / config.fps)
        exposure_s = config.exposure_us * 1e-6
        self.streams = [CameraStream(g, config.queue, exposure_s, stall_s) for g in (left, right) if g is not None]
        self.stats = LiveStats([s.stats for s in self.streams])
        self.name = left.name

    def _checked(self, stream: CameraStream, width: int) -> Iterator[tuple[float, np.ndarray]]:
        """The stream, refused in one line if the device delivers another size than the rig's."""
        height = self.image_size[1]
        for k, (stamp, image) in enumerate(stream):
            if k == 0 and (image.shape[1], image.shape[0]) != (width, height):
                raise SourceError(f"{stream.stats.name} delivers {image.shape[1]}x{image.shape[0]} frames but the "
                                  f"rig was calibrated at {width}x{height}"
                                  + (" (side by side: twice the rig's width)" if self.side_by_side else ""))
            yield stamp, image

    def __iter__(self) -> Iterator[StereoFrame]:
        for stream in self.streams:
            stream.start()
        try:
            width = self.image_size[0]
            if self.side_by_side:
                for index, (stamp, image) in enumerate(self._checked(self.streams[0], 2 * width)):
                    self.stats.pairing.pairs += 1
                    yield StereoFrame(index, stamp, image[:, :width], image[:, width:])
                return
            window = self.config.pair_window / self.config.fps
            pairs = pair_by_stamp(self._checked(self.streams[0], width), self._checked(self.streams[1], width),
                                  window, self.stats.pairing)
            for index, (t, left, right, _, _) in enumerate(pairs):
                yield StereoFrame(index, t, left, right)
        finally:
            self.close()

    def close(self) -> None:
        for stream in self.streams:
            stream.stop()


def open_camera(spec: str, config: CameraConfig, size: tuple[int, int]) -> Grabber:
    if spec.startswith(PLAY_PREFIX):
        return RecordingCamera.from_folder(spec[len(PLAY_PREFIX):], config.fps)
    return OpenCVCamera(spec, config, size)


def open_live(left: str | None, right: str | None, stereo: str | None, config: CameraConfig,
              image_size: tuple[int, int]) -> LiveStereoSource:
    """The live source that ``--left/--right`` or ``--stereo`` name (see :func:`is_live`)."""
    height = config.height or image_size[1]
    if stereo is not None:
        size = (config.width or 2 * image_size[0], height)
        return LiveStereoSource(open_camera(stereo, config, size), None, config, image_size)
    width = config.width or image_size[0]
    if left is None or right is None:
        raise SourceError("give both --left and --right cameras, or one side-by-side --stereo device")
    if left == right:
        raise SourceError(f"--left and --right are the same camera {left}; a side-by-side device is --stereo {left}")
    opened = open_camera(left, config, (width, height))
    try:
        other = open_camera(right, config, (width, height))
    except BaseException:
        opened.close()
        raise
    if isinstance(opened, RecordingCamera) and isinstance(other, RecordingCamera):
        other.start = opened.start = time.monotonic() + 0.05  # one clock for the pair, as two real cameras share
    return LiveStereoSource(opened, other, config, image_size)
