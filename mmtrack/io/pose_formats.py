"""The pose outputs by name: one registry that picks a writer by the format asked for, or by the path's ending.

``csv`` (``contracts.md``'s columns; ``-`` is standard output), ``tum`` (a file
per body) and ``rosbag`` (a rosbag2 with a PoseWithCovarianceStamped topic per
body and /tf). A new format is one entry: its endings and a factory.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mmtrack.config import PublishConfig
from mmtrack.errors import MmtrackError
from mmtrack.io.poses import PoseSink, PoseWriter


def _rosbag(path: str, bodies: Sequence[str], publish: PublishConfig) -> PoseWriter:
    from mmtrack.io.ros import RosNames
    from mmtrack.io.rosbag import BagPoseSink

    return BagPoseSink(path, list(bodies), RosNames.from_config(publish))


@dataclass(frozen=True)
class PoseFormat:
    name: str
    endings: tuple[str, ...]  # path endings that choose it when no format is named
    open: Callable[[str, Sequence[str], PublishConfig], PoseWriter]


FORMATS = {f.name: f for f in (
    PoseFormat("csv", (".csv",), lambda path, bodies, _: PoseSink(path, bodies, fmt="csv")),
    PoseFormat("tum", (".tum",), lambda path, bodies, _: PoseSink(path, bodies, fmt="tum")),
    PoseFormat("rosbag", (".bag",), _rosbag),
)}
#: what a path with no known ending is written as
DEFAULT_FORMAT = "csv"


def format_of(path: str | Path, name: str | None = None) -> PoseFormat:
    """The format named, or the one the path's ending names (CSV for any other)."""
    if name is not None:
        if name not in FORMATS:
            raise MmtrackError(f"unknown pose format {name!r}; one of {', '.join(FORMATS)}")
        return FORMATS[name]
    text = str(path).lower()
    return next((f for f in FORMATS.values() if text.endswith(f.endings)), FORMATS[DEFAULT_FORMAT])


def open_pose_writer(path: str | Path, bodies: Sequence[str], name: str | None = None,
                     publish: PublishConfig | None = None) -> PoseWriter:
    """A writer of the bodies' estimates to ``path`` (use it as a context manager, or close it)."""
    return format_of(path, name).open(str(path), list(bodies), publish or PublishConfig())
