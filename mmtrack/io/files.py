"""Reading the user's text files, with one-line errors that name the file."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO

import numpy as np
import yaml

from mmtrack.errors import InputFileError, MmtrackError


def read_text(path: str | Path, error: type[InputFileError] = InputFileError, encoding: str = "utf-8") -> str:
    path = Path(path)
    try:
        return path.read_text(encoding=encoding)
    except FileNotFoundError:
        raise error(path, "no such file") from None
    except IsADirectoryError:
        raise error(path, "is a folder, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(path, f"cannot read: {exc}") from None


def read_image(path: str | Path, flags: int | None = None) -> np.ndarray:
    """``cv2.imread``, with the decoder's own stderr lines (libpng's ``libpng error: ...``) folded into the one-line
    error instead of printed beside it; on success, those lines are dropped."""
    import cv2

    with _native_stderr_captured() as captured:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if flags is None else flags)
    decoder_lines = [line for line in captured if line.startswith(DECODER_PREFIXES)]
    sys.stderr.write("".join(line + "\n" for line in captured if not line.startswith(DECODER_PREFIXES)))
    if image is None:
        reason = OPENCV_LOG_PREFIX.sub("", decoder_lines[-1]) if decoder_lines else ""
        raise InputFileError(path, "cannot read as an image" + (f" ({reason})" if reason else ""))
    return image


#: what image decoders print on their own (C code writing to file descriptor 2, past Python's sys.stderr),
#: and OpenCV's own log lines from inside imread ("[ERROR:0@1.2] global grfmt_png.cpp:296 readHeader ...")
DECODER_PREFIXES = ("libpng", "Corrupt JPEG", "Premature end of JPEG", "TIFF", "libtiff", "[ERROR:", "[ WARN:",
                    "[ INFO:")
OPENCV_LOG_PREFIX = re.compile(r"^\[\s*[A-Z]+:\d+@[\d.]+\]\s+global\s+\S+\s+\S+\s+")
_capture_lock = threading.Lock()
_capture_file: IO[bytes] | None = None


@contextlib.contextmanager
def _native_stderr_captured() -> Iterator[list[str]]:
    """File descriptor 2 sent to a scratch file for the block; the lines written meanwhile are in the list after.

    Other threads' stderr lines written in that moment are captured too: callers print back what is not theirs.
    """
    global _capture_file
    lines: list[str] = []
    with _capture_lock:
        if _capture_file is None:
            _capture_file = tempfile.TemporaryFile()
        sys.stderr.flush()
        saved = os.dup(2)
        _capture_file.seek(0)
        _capture_file.truncate()
        os.dup2(_capture_file.fileno(), 2)
        try:
            yield lines
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            _capture_file.seek(0)
            lines.extend(_capture_file.read().decode("utf-8", "replace").splitlines())


def read_yaml(path: str | Path, error: type[InputFileError] = InputFileError) -> object:
    """Parsed YAML; a syntax error names its line."""
    text = read_text(path, error)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise error(Path(path), f"not valid YAML{where}") from None


def read_csv_rows(path: str | Path, encoding: str = "utf-8") -> list[list[str]]:
    """Every row of a CSV file (``utf-8-sig`` drops a byte-order mark, as Windows tools write)."""
    return list(csv.reader(read_text(path, encoding=encoding).splitlines()))


def csv_text(rows: Iterable[Sequence[object]]) -> str:
    """Rows as CSV text, to be written in one piece."""
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    return buffer.getvalue()


class WholeFrameFiles:
    """Text files written a frame at a time, each frame whole or not at all.

    Each frame's text is written and flushed (a crash loses nothing already written). On a write error
    (a full disk) every file is cut back to its length after the last whole frame and closed, and one
    :class:`MmtrackError` says so: a row cut short would make a CSV unreadable, and what came before
    it must stay.
    """

    def __init__(self, label: str | Path, paths: dict[str, Path], stream: IO[str] | None = None) -> None:
        """``paths``: a file per key, opened for writing; or ``stream`` (standard output) under the key ""."""
        self.label = label
        self.frames = 0
        self._handles: dict[str, IO[str] | _Unclosed] = {}
        self._whole: dict[str, int] = {}
        self._truncatable = stream is None
        try:
            if stream is not None:
                self._handles[""] = _Unclosed(stream)
            for key, path in paths.items():
                self._handles[key] = Path(path).open("w", newline="", encoding="utf-8")
                self._whole[key] = 0
        except OSError as exc:
            self._cut_back()
            raise MmtrackError(f"{label}: cannot write: {exc.strerror}") from None

    def put(self, texts: dict[str, str], frame: bool = True) -> None:
        """Write and flush each file's text; ``frame``: it completes a frame (a header does not)."""
        try:
            for key, text in texts.items():
                handle = self._handles[key]
                handle.write(text)
                handle.flush()
                if self._truncatable:
                    self._whole[key] = handle.tell()
        except OSError as exc:
            self._cut_back()
            raise MmtrackError(f"{self.label}: cannot write: {exc.strerror}; the {self.frames} frames before "
                               "are kept whole") from None
        self.frames += int(frame)

    def _cut_back(self) -> None:
        for key, handle in self._handles.items():
            try:
                handle.close()
            except OSError:
                pass  # its buffer could not be written either; the file is cut below
            if self._truncatable:
                with contextlib.suppress(OSError):
                    os.truncate(handle.name, self._whole.get(key, 0))
        self._handles = {}

    def close(self) -> None:
        try:
            for handle in self._handles.values():
                handle.close()
        except OSError as exc:
            self._cut_back()
            raise MmtrackError(f"{self.label}: cannot write: {exc.strerror}; the {self.frames} frames before "
                               "are kept whole") from None
        self._handles = {}


class _Unclosed:
    """Standard output as a file to write: written and flushed, never closed (it is not ours)."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream
        self.name = "<stdout>"

    def write(self, text: str) -> int:
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()

    def close(self) -> None:
        self.stream.flush()

    def tell(self) -> int:  # pragma: no cover - standard output is never truncated, so never asked
        return 0
