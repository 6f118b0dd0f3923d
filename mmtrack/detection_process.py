"""Detection in a second process, a few frames ahead of tracking: the pipelined mode's front end.

Tracking cannot overlap detection in a thread: the Python between the
compiled calls and GTSAM's binding hold the GIL, so two threads only take turns
(measured slower than one). A process has its own interpreter. Frames go to it
one of two ways, and the blobs (a few hundred bytes) come back through a pipe.
The worker runs the same detectors, in frame order, so the blobs are bit for
bit those of :meth:`FramePipeline.detect`.

* **Pulled** (Linux, where the kernel lets the worker read the caller's memory):
  the worker copies each pair straight out of the caller's arrays with
  ``process_vm_readv`` ("cross-memory attach", how MPI implementations move large
  messages between processes of one host). The copy then costs the worker's core,
  not the caller's, whose share bounds the rate. The caller does not ask its
  source for another frame until the worker has read the ones sent (a counter in
  shared memory), so a source that reuses its buffers is safe.
* **Slots**, elsewhere, and for a frame whose blobs the caller waits for at once
  (a live camera slower than tracking): the caller copies each pair into a ring of
  slots in shared memory, read in place by the worker. Its idle core copies cold
  memory faster than the worker pulls it.

Messages on the pipes are pickles, each after its length (four bytes), read
with exactly as many ``os.read`` bytes: nothing is buffered ahead, so the
worker can tell from ``select`` that a request is waiting, and it polls for a
while after each answer before it blocks (:data:`_POLL_SECONDS`).

Frames whose shape or type differs from the first frame's (which sized the
slots) are sent through the pipe instead, pickled, where they cannot be pulled.
"""

from __future__ import annotations

import ctypes
import functools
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
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from mmtrack.config import DetectorConfig
from mmtrack.detect import BlobDetector, Blobs, warm_up
from mmtrack.io.sources import StereoFrame

#: a request whose slot is this carries its images in the message
_INLINE = -1
#: ...and this, the addresses of its images in the caller's memory, for the worker to read (cross-memory attach)
_PULLED = -2
#: bytes of the shared segment before its slots: the sequence number of the last frame the worker has pulled
_HEADER_BYTES = 64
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
    """The inverse of :func:`packed`: the same numbers, each column a contiguous view of one writable buffer
    (float64 and contiguous already, the layout ``Blobs`` converts to: built as the detector builds them)."""
    data, background, noise, cluttered = message
    columns = np.frombuffer(bytearray(data), dtype=np.float64)
    count = len(columns) // _NUMBERS_PER_BLOB
    uv = columns[: 2 * count].reshape(count, 2)
    radius, area, peak, score, sigma = columns[2 * count :].reshape(5, count)
    return Blobs.from_kernel(uv, radius, area, peak, score, sigma, float(background), float(noise), int(cluttered))


class _IoVec(ctypes.Structure):
    """``struct iovec``: one span of memory, for ``process_vm_readv``."""

    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """This process's C library, errno kept (None where ctypes cannot load it): the standard library binds
    neither ``process_vm_readv`` nor ``prctl``."""
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _process_vm_readv():
    """libc's ``process_vm_readv`` (Linux 3.2 on), typed; None where there is none. Called through ctypes: the
    standard library has no binding, and numpy's own copies cannot reach another process."""
    libc = _libc()
    if not sys.platform.startswith("linux") or libc is None:
        return None
    try:
        function = libc.process_vm_readv
    except AttributeError:
        return None
    function.restype = ctypes.c_ssize_t
    function.argtypes = [ctypes.c_int, ctypes.POINTER(_IoVec), ctypes.c_ulong, ctypes.POINTER(_IoVec), ctypes.c_ulong,
                         ctypes.c_ulong]
    return function


class CrossMemoryReader:
    """Copies spans of another process's memory into local arrays (``process_vm_readv``, one call for them all)."""

    def __init__(self, pid: int, spans: int = 2) -> None:
        self.pid = pid
        self._read = _process_vm_readv()
        self._local = (_IoVec * spans)()
        self._remote = (_IoVec * spans)()

    def read(self, targets: list[np.ndarray], addresses: list[int]) -> None:
        """Fill each C-contiguous target with as many bytes from its address in the other process; OSError if
        the kernel refuses or reads short."""
        if self._read is None:
            raise OSError("process_vm_readv is not available here")
        total = 0
        for n, (target, address) in enumerate(zip(targets, addresses, strict=True)):
            self._local[n].iov_base, self._local[n].iov_len = target.ctypes.data, target.nbytes
            self._remote[n].iov_base, self._remote[n].iov_len = address, target.nbytes
            total += target.nbytes
        got = self._read(self.pid, self._local, len(targets), self._remote, len(targets), 0)
        if got != total:
            error = ctypes.get_errno() if got < 0 else 0
            raise OSError(error, f"process_vm_readv read {got} of {total} bytes of process {self.pid}"
                                 + (f": {os.strerror(error)}" if error else ""))

    def can_read(self, address: int, expected: bytes) -> bool:
        """Whether ``expected`` reads back from ``address`` (the kernel may refuse: Yama, seccomp, another OS)."""
        target = np.empty(len(expected), np.uint8)
        try:
            self.read([target], [address])
        except OSError:
            return False
        return target.tobytes() == expected


#: Yama's ``prctl`` option naming the one process (besides ancestors) that may read this one's memory
_PR_SET_PTRACER = 0x59616D61
#: prctl's remaining arguments, unsigned longs (passed as such: it is variadic)
_UNUSED_PRCTL_ARGUMENTS = (ctypes.c_ulong(0), ctypes.c_ulong(0), ctypes.c_ulong(0))
#: the worker (pid) this process has named so, if any: the option holds one process at a time
_reads_granted_to: int | None = None


def _yama_scope() -> int:
    """``kernel.yama.ptrace_scope``: 0 (or no Yama) lets a same-user process read this one's memory, 1 (Ubuntu's
    default) only ancestors and the process named by ``PR_SET_PTRACER``, 2 and 3 neither."""
    try:
        with open("/proc/sys/kernel/yama/ptrace_scope") as file:
            return int(file.read())
    except (OSError, ValueError):
        return 0


def _set_ptracer(pid: int) -> bool:
    """``prctl(PR_SET_PTRACER, pid)``: name the process that may read this one's memory (0: none)."""
    libc = _libc()
    try:
        return libc is not None and libc.prctl(_PR_SET_PTRACER, ctypes.c_ulong(pid), *_UNUSED_PRCTL_ARGUMENTS) == 0
    except AttributeError:
        return False


def _grant_reads(pid: int) -> bool:
    """Let the worker ``pid`` read this process's memory where Yama would not (scope 1), if no other worker of
    this process holds that grant already (it names one process: a second grant would revoke the first's)."""
    global _reads_granted_to
    scope = _yama_scope()
    if scope == 0:
        return True
    if scope > 1 or _reads_granted_to is not None or not _set_ptracer(pid):
        return False
    _reads_granted_to = pid
    return True


def _revoke_reads(pid: int) -> None:
    global _reads_granted_to
    if _reads_granted_to == pid:
        _set_ptracer(0)
        _reads_granted_to = None


def serve(requests: int, results: int) -> None:
    """The worker's loop: its settings first, then the frames' layout, then each requested pair, in order,
    until None.

    Messages (:func:`write_message`) are on the worker's stdin and stdout (a separate program,
    started with ``python -c``: nothing of the caller's ``__main__`` is re-run).
    Between the settings and the layout it loads its compiled kernels
    (:func:`mmtrack.detect.warm_up`), so that a worker launched before the
    cameras open (:meth:`DetectionProcess.launch`) keeps up from their first frame.
    The layout carries a probe of the caller's memory; the worker answers whether it could read it, which
    decides how frames are sent (pulled, or through the slots).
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
    memory_name, slots, shape, dtype, probe = layout  # probe: (caller's pid, address, its bytes) or None
    reader = CrossMemoryReader(probe[0]) if probe is not None else None
    write_message(results, ("layout", reader is not None and reader.can_read(probe[1], probe[2])))
    memory = _attach(memory_name)
    pulled_up_to = np.ndarray((1,), dtype=np.int64, buffer=memory.buf)
    ring = np.ndarray((slots, 2, *shape), dtype=np.dtype(dtype), buffer=memory.buf, offset=_HEADER_BYTES)
    left = right = None
    pulled: list[np.ndarray] = [np.empty(0, np.uint8), np.empty(0, np.uint8)]  # each camera's last pulled frame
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
            answer: tuple[PackedBlobs | None, PackedBlobs | None, str | None]
            try:
                if slot == _PULLED:
                    assert reader is not None  # only a worker that answered it can pull is sent these
                    sequence, spans = images
                    try:
                        for side, (_, image_shape, image_dtype) in enumerate(spans):
                            if pulled[side].shape != image_shape or pulled[side].dtype.str != image_dtype:
                                pulled[side] = np.empty(image_shape, np.dtype(image_dtype))
                        reader.read(pulled, [address for address, _, _ in spans])
                    finally:  # read or not, the caller may go on: it waits for this before reading its source
                        pulled_up_to[0] = sequence
                    left, right = pulled
                else:
                    left, right = (ring[slot, 0], ring[slot, 1]) if slot != _INLINE else images
                answer = (packed(left_detector.detect(left)), packed(right_detector.detect(right)), None)
            except Exception as exc:  # noqa: BLE001 - handed to the caller, who raises it
                answer = (None, None, f"{type(exc).__name__}: {exc}")
            write_message(results, answer)
    finally:
        del ring, pulled_up_to, left, right
        memory.close()


def _attach(name: str) -> shared_memory.SharedMemory:
    """The caller's segment, untracked here: the caller owns it.

    Python < 3.13 registers every attachment with a resource tracker of the attaching process, which would
    unlink the segment when this process ends (and warn of a leak), and which is a third interpreter started
    at the first frame (~40 ms of CPU, on two cores, in the first frames' time). 3.13 has ``track=False``;
    before it, registration is skipped while attaching (the module looks ``register`` up at each call).
    """
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg]  # 3.13's
    register = resource_tracker.register
    resource_tracker.register = lambda name, rtype: None
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register


class DetectionProcess:
    """A worker process that detects stereo frames ``depth`` frames ahead of the caller.

    Use as a context manager; :meth:`detected` yields each frame with its blobs,
    in order. The worker starts on the first frame, or before it with
    :meth:`launch`; the first frame's shape sizes the slots. It stops when
    the context ends, whatever happened.
    """

    def __init__(self, config: DetectorConfig, depth: int = 2, pull: bool = True) -> None:
        """``pull``: let the worker read frames from this process's memory where the kernel allows it (else,
        or with False, they are copied into the slots)."""
        self.config = config
        self.depth = depth
        self.slots = depth + 1  # the slot the worker reads never collides with the one being written
        self.pull = pull
        #: whether frames are being pulled by the worker (known once the first frame's layout is answered)
        self.pulling = False
        self._process: subprocess.Popen | None = None
        self._memory: shared_memory.SharedMemory | None = None
        self._ring: np.ndarray | None = None
        self._pulled_up_to: np.ndarray | None = None  # in the segment's header, written by the worker
        #: frames sent to be pulled by the worker (the others were copied into a slot or the message)
        self.frames_pulled = 0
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
            # The shared segment, made at the first frame, needs multiprocessing's resource tracker: a third
            # interpreter, whose start (~40 ms of CPU) fell in the first frames, beside the worker and this one,
            # on two cores. Started now, it starts while the worker loads its kernels.
            resource_tracker.ensure_running()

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
        """The shared segment, sized by the first frame, and the layout message; waits for the worker's answer
        to its probe: whether it can pull frames from this process's memory."""
        self.wait_ready()
        assert self._process is not None
        shape, dtype = frame.left.shape, frame.left.dtype
        self._memory = shared_memory.SharedMemory(create=True,
                                                  size=_HEADER_BYTES + self.slots * 2 * frame.left.nbytes)
        self._pulled_up_to = np.ndarray((1,), dtype=np.int64, buffer=self._memory.buf)
        self._pulled_up_to[0] = 0
        self._ring = np.ndarray((self.slots, 2, *shape), dtype=dtype, buffer=self._memory.buf, offset=_HEADER_BYTES)
        probe = np.frombuffer(os.urandom(64), dtype=np.uint8).copy()  # alive until the answer below
        asked = (os.getpid(), probe.ctypes.data, probe.tobytes()) if self.pull and _grant_reads(
            self._process.pid) else None
        self._put((self._memory.name, self.slots, shape, dtype.str, asked))
        answer = self._read()
        if not (isinstance(answer, tuple) and len(answer) == 2 and answer[0] == "layout"):
            raise RuntimeError(f"the detection process answered {answer!r} where it should answer the layout")
        self.pulling = asked is not None and answer[1] is True

    def _put(self, message) -> None:
        assert self._process is not None and self._process.stdin is not None
        write_message(self._process.stdin.fileno(), message)

    def _send(self, slot: int, frame: StereoFrame, pull: bool = True) -> int:
        """Hand a frame to the worker: pulled by it where it can and ``pull`` (or where the frame fits no slot),
        else copied into ``slot``, else (another size) in the message itself."""
        assert self._ring is not None
        fits = all(image.shape == self._ring.shape[2:] and image.dtype == self._ring.dtype
                   for image in (frame.left, frame.right))
        if (self.pulling and (pull or not fits) and frame.left.flags.c_contiguous
                and frame.right.flags.c_contiguous):
            self.frames_pulled += 1
            self._put((_PULLED, (self.frames_pulled, [(image.ctypes.data, image.shape, image.dtype.str)
                                                    for image in (frame.left, frame.right)])))
            return _PULLED
        if not fits:
            self._put((_INLINE, (np.ascontiguousarray(frame.left), np.ascontiguousarray(frame.right))))
            return _INLINE
        self._ring[slot, 0] = frame.left
        self._ring[slot, 1] = frame.right
        self._put((slot, None))
        return slot

    def _wait_pulled(self) -> None:
        """Return once the worker has read every frame sent to be pulled: their buffers are the source's again.
        (It reads each as soon as it takes the request, well before its blobs are due.)"""
        if self._pulled_up_to is None:
            return
        while self._pulled_up_to[0] < self.frames_pulled:
            assert self._process is not None
            if self._process.poll() is not None:
                raise RuntimeError(f"the detection process stopped (exit status {self._process.poll()})")
            time.sleep(0)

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
            self._wait_pulled()
            asked, asked_cpu = time.perf_counter(), time.thread_time()
            frame = next(iterator, None)
            if frame is None:
                break
            idle = (time.perf_counter() - asked) - (time.thread_time() - asked_cpu)
            if self._ring is None:
                self._start(frame)
            starved = idle > caller
            # A starved caller waits for this frame's blobs at once: its own copy into a slot is then the shorter
            # way (a pull of cold memory costs the worker ~2x a copy: 0.68 against 0.82 ms a frame, send to
            # blobs, median, frames 10 ms apart); a caller with work in hand pulls, the copy off its core.
            self._send(slot, frame, pull=not starved)
            slot = (slot + 1) % self.slots
            pending.append(frame)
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
            _revoke_reads(process.pid)
            # An interpreter takes a few tenths of a second to exit: reap it in the background instead of
            # holding up the end of the caller's stream (unlinking the memory below is safe meanwhile).
            threading.Thread(target=_reap, args=(process,), daemon=True).start()
        if self._memory is not None:
            self._ring = self._pulled_up_to = None
            self._memory.close()
            self._memory.unlink()
            self._memory = None


def _abandon(process: subprocess.Popen) -> None:
    """End a worker no one closed: at the end of its requests it stops by itself."""
    _revoke_reads(process.pid)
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
