"""The ``mmtrack`` command (and ``python -m mmtrack``).

Only ``os``, ``signal`` and ``sys`` are imported before the handler is in place, so a Ctrl-C while the command
starts up (its imports of argparse, OpenCV and GTSAM take a second or two) ends it in one line with status 130,
as a Ctrl-C later does, instead of a traceback from inside an import.
"""

import os
import signal
import sys

#: set by the command's SIGINT handler: C code that swallows the KeyboardInterrupt leaves no other trace of it
_interrupted = False


def _interrupt(_signum: int, _frame: object) -> None:
    """Python's own Ctrl-C handler, which also notes that the interrupt came."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is a Ctrl-C, or an error that one caused.

    A SIGINT that lands while a compiled extension initializes (GTSAM's pybind11 module calls into numpy
    then) comes back as ``ImportError: initialization failed`` with the KeyboardInterrupt as its cause. One
    that lands while numpy's C core imports ``datetime`` comes back as ``ImportError: PyCapsule_Import could
    not import module "datetime"`` with no cause at all (seen in CI): the command's handler noted it."""
    if _interrupted:
        return True
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return True
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return False


def main() -> int:
    # OpenCV's and FFmpeg's own log lines ("[ WARN:0@1.2] ... can't open camera by index", "[mjpeg @ 0x...]
    # overread") would stand beside the command's one-line error; set these variables to see them again.
    os.environ.setdefault("OPENCV_LOG_LEVEL", "FATAL")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not where the caller ignores Ctrl-C
        signal.signal(signal.SIGINT, _interrupt)
    try:
        from mmtrack.cli import main as run

        return run()
    except BaseException as exc:  # a Ctrl-C, or the ImportError one caused (is_interrupt)
        if not is_interrupt(exc):
            raise
        sys.stderr.write("interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
