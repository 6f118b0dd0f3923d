"""The ``mmtrack`` command (and ``python -m mmtrack``).

Only ``os`` and ``sys`` are imported before the handler is in place, so a Ctrl-C while the command starts up
(its imports of argparse, OpenCV and GTSAM take a second or two) ends it in one line with status 130,
as a Ctrl-C later does, instead of a traceback from inside an import.
"""

import os
import sys


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is a Ctrl-C, or an error that one caused.

    A SIGINT that lands while a compiled extension initializes (GTSAM's pybind11 module calls into numpy
    then) comes back as ``ImportError: initialization failed`` with the KeyboardInterrupt as its cause."""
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
