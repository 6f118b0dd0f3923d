"""Detection in a second process, a few frames ahead of tracking: the pipelined mode's front end.

Tracking cannot overlap detection in a thread: the Python between the
compiled calls and GTSAM's binding hold the GIL, so two threads only take turns
(measured slower than one). A process has its own interpreter. Frames go to it
through shared memory — a ring of slots, each holding one stereo pair, written
by the caller and read in place by the worker — and the blobs (a few hundred
bytes) come back through a pipe. The worker runs the same detectors, in frame
order, so the blobs are bit for bit those of :meth:`FramePipeline.detect`.

Messages on the pipes are pickles, each after its length (four bytes), read
with exactly as many ``os.read`` bytes: nothing is buffered ahead, so the
worker can tell from ``select`` that a request is waiting, and it polls for a
while after each answer before it blocks (:data:`_POLL_SECONDS`).

Frames whose shape or type differs from the first frame's (which sized the
slots) are sent through the pipe instead, pickled.
"""

from __future__ import annotations

import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Iterable, Iterator
from multiprocessing import shared_memory

import numpy as np

from mmtrack.config import DetectorConfig
from mmtrack.detect import BlobDetector, Blobs, warm_up
from mmtrack.io.sources import StereoFrame

#: a request whose slot is this carries its images in the message
_INLINE = -1
#: how long the worker polls for the next request before it blocks on the pipe. Waking a blocked process
#: costs the caller's write 20-40 us (measured on a 2-core VM: 32 us median, 12 polled), a few percent of a frame
#: on the critical path; a source at full speed sends its next frame well within this. A camera at 30 fps
#: leaves the worker idle most of a period: it then blocks, having spent this much of each period polling.
_POLL_SECONDS = 0.002
_LENGTH = struct.Struct("<I")


def write_message(fd: int, message) -> None:
    """One message on a pipe: its pickle's length, then the pickle, in as few writes as the pipe takes."""
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_LENGTH.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _read_exactly(fd: int, count: int) -> bytes:
    parts, remaining = [], count
    while remaining:
        part = os.read(fd, remaining)
        if not part:
            raise EOFError
        parts.append(part)
        remaining -= len(part)
    return parts[0] if len(parts) == 1 else b"".join(parts)


def read_message(fd: int):
    """The next message from a pipe (:func:`write_message`); EOFError when the other end has closed it."""
    (length,) = _LENGTH.unpack(_read_exactly(fd, _LENGTH.size))
    return pickle.loads(_read_exactly(fd, length))


def _poll(fd: int, seconds: float) -> None:
    """Return once ``fd`` has something to read, or ``seconds`` have passed."""
    deadline = time.perf_counter() + seconds
    while not select.select([fd], [], [], 0.0)[0] and time.perf_counter() < deadline:
        pass


#: a frame's blobs on the wire: their columns one after another as bytes, then background, noise and cluttered
PackedBlobs = tuple[bytes, float, float, int]
#: numbers a blob has on the wire: uv (two), radius, area, peak, score, sigma
_NUMBERS_PER_BLOB = 7


def packed(blobs: Blobs) -> PackedBlobs:
    """Blobs as the worker sends them. Pickled as they are, their eight numpy objects cost ~10 us each, on both
    sides of the pipe and on the caller's critical path; one ``bytes`` costs one."""
    columns = np.concatenate((blobs.uv.ravel(), blobs.radius, blobs.area, blobs.peak, blobs.score, blobs.sigma))
    return columns.tobytes(), blobs.background, blobs.noise, blobs.cluttered


def unpacked(message: PackedBlobs) -> Blobs:
    """The inverse of :func:`packed`: the same numbers, each column a contiguous view of one writable buffer."""
    data, background, noise, cluttered = message
    columns = np.frombuffer(bytearray(data), dtype=np.float64)
    count = len(columns) // _NUMBERS_PER_BLOB
    uv = columns[: 2 * count].reshape(count, 2)
    radius, area, peak, score, sigma = columns[2 * count :].reshape(5, count)
    return Blobs(uv, radius, area, peak, score, sigma, background, noise, cluttered)


def serve(requests: int, results: int) -> None:
    """The worker's loop: its settings first, then the frames' layout, then each requested pair, in order,
    until None.

    Messages (:func:`write_message`) are on the worker's stdin and stdout (a separate program,
    started with ``python -c``: nothing of the caller's ``__main__`` is re-run).
    Between the settings and the layout it loads its compiled kernels
    (:func:`mmtrack.detect.warm_up`), so that a worker launched before the
    cameras open (:meth:`DetectionProcess.launch`) keeps up from their first frame.
    """
    import cv2

    cv2.setNumThreads(1)  # one core is this process's share; OpenCV's own pool would compete with tracking
    try:
        config = read_message(requests)
        write_message(results, ("ready", warm_up(config)))
        layout = read_message(requests)
    except EOFError:  # the caller is gone
        return
    if layout is None:  # launched, closed before any frame
        return
    memory_name, slots, shape, dtype = layout
    memory = shared_memory.SharedMemory(name=memory_name)
    # The caller owns the segment. Python < 3.13 registers every attachment with a resource tracker that
    # would unlink it when this process ends (and warn of a leak): only the creator's tracker should.
    try:
        from multiprocessing import resource_tracker

        resource_tracker.unregister(memory._name, "shared_memory")  # type: ignore[attr-defined]  # noqa: SLF001 - no public handle before 3.13
    except (ImportError, AttributeError, KeyError):
        pass
    ring = np.ndarray((slots, 2, *shape), dtype=np.dtype(dtype), buffer=memory.buf)
    left = right = None
    left_detector, right_detector = BlobDetector(config), BlobDetector(config)
    try:
        while True:
            try:
                _poll(requests, _POLL_SECONDS)
                request = read_message(requests)
            except EOFError:  # the caller is gone: nothing left to answer
                break
            if request is None:
                break
            slot, images = request
            left, right = (ring[slot, 0], ring[slot, 1]) if slot != _INLINE else images
            answer: tuple[PackedBlobs | None, PackedBlobs | None, str | None]
            try:
                answer = (packed(left_detector.detect(left)), packed(right_detector.detect(right)), None)
            except Exception as exc:  # noqa: BLE001 - handed to the caller, who raises it
                answer = (None, None, f"{type(exc).__name__}: {exc}")
            write_message(results, answer)
    finally:
        del ring, left, right
        memory.close()


class DetectionProcess:
    """A worker process that detects stereo frames ``depth`` frames ahead of the caller.

    Use as a context manager; :meth:`detected` yields each frame with its blobs,
    in order. The worker starts on the first frame, or before it with
    :meth:`launch`; the first frame's shape sizes the slots. It stops when
    the context ends, whatever happened.
    """

    def __init__(self, config: DetectorConfig, depth: int = 2) -> None:
        self.config = config
        self.depth = depth
        self.slots = depth + 1  # the slot the worker reads never collides with the one being written
        self._process: subprocess.Popen | None = None
        self._memory: shared_memory.SharedMemory | None = None
        self._ring: np.ndarray | None = None
        self._abandoned: weakref.finalize | None = None
        self._warm_up_blobs: int | None = None  # reported by the worker once its kernels are loaded

    def __enter__(self) -> DetectionProcess:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def launch(self) -> None:
        """Start the worker now, ahead of the first frame: it starts its interpreter and loads its kernels
        while the caller opens its cameras (a second or more; otherwise the first frames wait for it)."""
        if self._process is None:
            self._process = subprocess.Popen(
                [sys.executable, "-c", "from mmtrack.detection_process import main; main()"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)  # the pipes' ends are read as fds
            # a worker launched and then dropped without close() (a tracker warmed up, never run) ends with it
            self._abandoned = weakref.finalize(self, _abandon, self._process)
            self._put(self.config)

    def wait_ready(self) -> int:
        """Launch the worker if need be and wait until its kernels are loaded; returns the blobs its warm-up
        frame gave (two)."""
        self.launch()
        if self._warm_up_blobs is None:
            message = self._read()
            if not (isinstance(message, tuple) and len(message) == 2 and message[0] == "ready"):
                raise RuntimeError(f"the detection process answered {message!r} where it should report ready")
            self._warm_up_blobs = int(message[1])
        return self._warm_up_blobs

    def _start(self, frame: StereoFrame) -> None:
        self.launch()
        shape, dtype = frame.left.shape, frame.left.dtype
        self._memory = shared_memory.SharedMemory(create=True, size=self.slots * 2 * frame.left.nbytes)
        self._ring = np.ndarray((self.slots, 2, *shape), dtype=dtype, buffer=self._memory.buf)
        self._put((self._memory.name, self.slots, shape, dtype.str))

    def _put(self, message) -> None:
        assert self._process is not None and self._process.stdin is not None
        write_message(self._process.stdin.fileno(), message)

    def _send(self, slot: int, frame: StereoFrame) -> int:
        assert self._ring is not None
        fits = all(image.shape == self._ring.shape[2:] and image.dtype == self._ring.dtype
                   for image in (frame.left, frame.right))
        if not fits:
            self._put((_INLINE, (np.ascontiguousarray(frame.left), np.ascontiguousarray(frame.right))))
            return _INLINE
        self._ring[slot, 0] = frame.left
        self._ring[slot, 1] = frame.right
        self._put((slot, None))
        return slot

    def _read(self):
        assert self._process is not None and self._process.stdout is not None
        try:
            return read_message(self._process.stdout.fileno())
        except EOFError:
            raise RuntimeError(f"the detection process stopped (exit status {self._process.poll()})") from None

    def _receive(self) -> tuple[Blobs, Blobs]:
        self.wait_ready()
        left, right, error = self._read()
        if error is not None:
            raise RuntimeError(f"detection failed in the worker process: {error}")
        return unpacked(left), unpacked(right)

    def detected(self, frames: Iterable[StereoFrame]) -> Iterator[tuple[StereoFrame, tuple[Blobs, Blobs]]]:
        """Each frame with its (left, right) blobs, in order.

        Up to ``depth`` frames are detected ahead while the caller works, as
        long as the source keeps up. A source that left this thread idle
        longer, waiting for a frame, than the caller took over the last one (live cameras at their
        frame rate) gains nothing from looking ahead: each frame is then
        handed on as soon as it is detected, instead of ``depth`` frame
        periods later. Reading a recording is work, not idleness (this
        thread's CPU time counts it), and keeps the look-ahead. Which of the
        two happens changes when a frame is yielded, never what is yielded.
        """
        pending: deque[StereoFrame] = deque()
        slot = 0
        iterator = iter(frames)
        caller = 0.0  # seconds the caller took over the last frame yielded
        while True:
            asked, asked_cpu = time.perf_counter(), time.thread_time()
            frame = next(iterator, None)
            if frame is None:
                break
            idle = (time.perf_counter() - asked) - (time.thread_time() - asked_cpu)
            if self._ring is None:
                self._start(frame)
            self._send(slot, frame)
            slot = (slot + 1) % self.slots
            pending.append(frame)
            starved = idle > caller
            while pending and (starved or len(pending) > self.depth):
                blobs = self._receive()
                handed = time.perf_counter()
                yield pending.popleft(), blobs
                caller = time.perf_counter() - handed
        while pending:
            yield pending.popleft(), self._receive()

    def close(self) -> None:
        if self._process is not None:
            process, self._process = self._process, None
            self._warm_up_blobs = None
            if self._abandoned is not None:
                self._abandoned.detach()
            try:
                assert process.stdin is not None  # started with stdin=PIPE
                write_message(process.stdin.fileno(), None)
                process.stdin.close()
            except OSError:  # it is gone already
                process.kill()
            # An interpreter takes a few tenths of a second to exit: reap it in the background instead of
            # holding up the end of the caller's stream (unlinking the memory below is safe meanwhile).
            threading.Thread(target=_reap, args=(process,), daemon=True).start()
        if self._memory is not None:
            self._ring = None
            self._memory.close()
            self._memory.unlink()
            self._memory = None


def _abandon(process: subprocess.Popen) -> None:
    """End a worker no one closed: at the end of its requests it stops by itself."""
    try:
        assert process.stdin is not None  # started with stdin=PIPE
        process.stdin.close()
    except OSError:
        process.kill()
    threading.Thread(target=_reap, args=(process,), daemon=True).start()


def _reap(process: subprocess.Popen) -> None:
    try:
        process.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def main() -> None:
    """The worker program's entry: protocol on stdin and the original stdout."""
    # answers go out on the original stdout; anything a library prints lands on stderr, not in the protocol
    answers = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    serve(0, answers)
