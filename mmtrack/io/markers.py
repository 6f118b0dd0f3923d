"""``mmtrack markers``' output: one CSV row per matched marker per frame (``contracts.md``).

``t,frame,marker,x,y,z,u_left,v_left,u_right,v_right``: ``marker`` is the
frame's own index of the marker (or its persistent identity when asked for),
x, y, z in the left camera frame (metres), the pixels the raw detections.
Written a whole frame at a time (:class:`~mmtrack.io.files.WholeFrameFiles`):
a full disk cuts the file back to its last whole frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmtrack.io.files import WholeFrameFiles, csv_text
from mmtrack.triangulate import MarkerPoints

MARKER_COLUMNS = ["t", "frame", "marker", "x", "y", "z", "u_left", "v_left", "u_right", "v_right"]


class MarkerCsvSink:
    """Writes each frame's triangulated markers to ``path`` (``-`` is not offered: the file is cut back on a
    write error)."""

    def __init__(self, path: str | Path) -> None:
        self.files = WholeFrameFiles(str(path), {"": Path(path)})
        self.files.put({"": csv_text([MARKER_COLUMNS])}, frame=False)
        self.rows = 0

    def write(self, t: float, frame: int, points: MarkerPoints, ids: np.ndarray | None = None) -> None:
        """One frame's markers; ``ids`` their identities (default: their index in the frame)."""
        ids = np.arange(len(points)) if ids is None else ids
        self.files.put({"": csv_text([repr(t), frame, int(ids[k]), *map(repr, points.points[k].tolist()),
                                      *map(repr, points.uv_left[k].tolist()), *map(repr, points.uv_right[k].tolist())]
                                     for k in range(len(points)))})
        self.rows += len(points)

    def close(self) -> None:
        self.files.close()

    def __enter__(self) -> MarkerCsvSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
