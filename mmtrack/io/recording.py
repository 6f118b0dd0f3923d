"""``--record DIR``: the frames a tracker saw, written as a recording folder as they arrive.

The folder is what ``mmtrack sim`` writes and ``mmtrack track`` reads:
``left/NNNNNN.png``, ``right/NNNNNN.png``, ``stamps.csv`` (``frame,t``) and the
``rig.yaml`` the frames were taken with. Each pair's images are written, then
its stamp row, then the row is flushed: the stamps never name a frame whose
images are missing, and a crash loses at most the frames not yet written.

Encoding a pair as PNG takes ~20 ms, an RGB frame ~30 ms: on the thread that
takes frames from live cameras that is most of a 30 Hz period, and frames
would be dropped while it writes. ``background=True`` hands the writing to a
:class:`WriterThread` (OpenCV's encoder releases the GIL, so it runs beside the
capture on another core); ``close`` waits until every frame handed over is on
disk, so an error or Ctrl-C that ends the run loses none of them (a killed
process loses those still queued: on a disk that keeps up, one or two).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from pathlib import Path

import cv2

from mmtrack.errors import MmtrackError
from mmtrack.io.sources import StereoFrame

#: fast, lossless: a 640x480 pair of the simulator's noisy frames takes ~20 ms here (dark real frames, less)
PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class WriterThread:
    """Runs writing jobs in the order handed over, on one thread of its own.

    A job that fails (a full disk) ends the writing: the jobs after it are
    discarded, and its error is raised by the next ``submit`` or ``drain``.
    The queue is unbounded: a slow disk costs memory for a while, never frames.
    """

    def __init__(self, name: str) -> None:
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                if self.error is None:
                    job()
            except BaseException as exc:  # raised in the thread that hands the jobs over
                self.error = exc
            finally:
                self._jobs.task_done()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def submit(self, job: Callable[[], None]) -> None:
        self._raise()
        self._jobs.put(job)

    def drain(self) -> None:
        """Returns when every job handed over has run."""
        self._jobs.join()
        self._raise()

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join()
        self._raise()


class RecordingWriter:
    def __init__(self, folder: str | Path, rig=None, background: bool = False) -> None:
        self.folder = Path(folder)
        if self.folder.exists() and (not self.folder.is_dir() or any(self.folder.iterdir())):
            raise MmtrackError(f"{self.folder}: exists and is not an empty folder (a recording is new)")
        try:
            for side in ("left", "right"):
                (self.folder / side).mkdir(parents=True, exist_ok=True)
            if rig is not None:
                from mmtrack.io.rig_files import save_rig

                save_rig(rig, self.folder / "rig.yaml", comment="the rig these frames were tracked with")
            self.stamps = (self.folder / "stamps.csv").open("w", encoding="utf-8")
            self.stamps.write("frame,t\n")
            self.stamps.flush()
        except OSError as exc:
            raise MmtrackError(f"{self.folder}: cannot write: {exc.strerror}") from None
        self.frames = 0
        self._thread = WriterThread(f"recording {self.folder}") if background else None

    def write(self, frame: StereoFrame) -> None:
        """The pair and its stamp row, now or (``background``) in the writer's thread, in the order given."""
        if self._thread is None:
            self._write(frame)
        else:
            self._thread.submit(lambda: self._write(frame))

    def _write(self, frame: StereoFrame) -> None:
        name = f"{self.frames:06d}.png"
        for side, image in (("left", frame.left), ("right", frame.right)):
            if not cv2.imwrite(str(self.folder / side / name), image, PNG_FAST):
                raise MmtrackError(f"{self.folder / side / name}: cannot write the image (disk full?); "
                                   f"the {self.frames} frames before are kept")
        try:
            self.stamps.write(f"{self.frames},{frame.t!r}\n")
            self.stamps.flush()
        except OSError as exc:
            raise MmtrackError(f"{self.folder}/stamps.csv: cannot write: {exc.strerror}") from None
        self.frames += 1

    def flush(self) -> None:
        """Returns when every frame handed over is on disk (a write's error is raised here)."""
        if self._thread is not None:
            self._thread.drain()

    def close(self) -> None:
        """Every frame handed over is written (a write's error is raised here), then the stamps close."""
        try:
            if self._thread is not None:
                self._thread.close()
        finally:
            try:
                self.stamps.close()
            except OSError:
                pass  # every row was flushed as it was written

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
