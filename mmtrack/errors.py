"""One exception family for the whole package.

Every error a user can cause (a bad file, a bad flag, mismatched inputs) is an
:class:`MmtrackError`; its message is one line saying what was expected and what
was found, so the command line can print it as it is and exit with status 2.
"""

from __future__ import annotations

import logging
from pathlib import Path

#: where hints go: a warning a user plainly needs (their input is legal but looks wrong); the command line
#: prints each as one line, ``mmtrack: warning: ...``
log = logging.getLogger("mmtrack")


def hint(source: str | Path, message: str) -> None:
    """One warning line about ``source``: not an error, but most likely a mistake."""
    log.warning("%s: %s", source, message)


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


def need(module: str, extra: str, what: str) -> None:
    """Import ``module`` for ``what``, or refuse in one line naming the extra that installs it."""
    import importlib

    try:
        importlib.import_module(module)
    except ImportError:
        raise MmtrackError(f"{what} needs the '{module}' package: pip install 'mmtrack[{extra}]'") from None
