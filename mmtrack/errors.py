"""One exception family for the whole package.

Every error a user can cause (a bad file, a bad flag, mismatched inputs) is an
:class:`MmtrackError`; its message is one line saying what was expected and what
was found, so the command line can print it as it is and exit with status 2.
"""

from __future__ import annotations

from pathlib import Path


class MmtrackError(Exception):
    """Base of every user-facing error in mmtrack."""


class InputFileError(MmtrackError):
    """A file given by the user is missing, unreadable or malformed."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConfigError(InputFileError):
    """A tracker configuration key is unknown, of the wrong type or out of range."""


class SourceError(MmtrackError):
    """Stereo input sources disagree (frame counts, stamps) or cannot be read."""


class FrameError(MmtrackError, ValueError):
    """A frame handed to the tracker cannot be what the rig saw: the wrong image size, a time that is not finite.

    A ``ValueError`` too, for callers of the Python API.
    """
