"""``--record DIR``: the frames a tracker saw, written as a recording folder as they arrive.

The folder is what ``mmtrack sim`` writes and ``mmtrack track`` reads:
``left/NNNNNN.png``, ``right/NNNNNN.png``, ``stamps.csv`` (``frame,t``) and the
``rig.yaml`` the frames were taken with. Each pair's images are written, then
its stamp row, then the row is flushed: a crash or Ctrl-C loses at most the
frame in flight, and the stamps never name a frame whose images are missing.
"""

from __future__ import annotations

from pathlib import Path

import cv2

from mmtrack.errors import MmtrackError
from mmtrack.io.sources import StereoFrame

#: fast, lossless: a 640x480 pair takes a few milliseconds
PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class RecordingWriter:
    def __init__(self, folder: str | Path, rig=None) -> None:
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

    def write(self, frame: StereoFrame) -> None:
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

    def close(self) -> None:
        try:
            self.stamps.close()
        except OSError:
            pass  # every row was flushed as it was written

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
