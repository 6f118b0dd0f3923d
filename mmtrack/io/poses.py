"""Pose files in and out: the contract's CSV (with covariance), TUM, and truth CSV.

CSV (``--out FILE.csv``): header, then one row per body per tracked frame::

    t,body,x,y,z,qx,qy,qz,qw,valid,c00,c01,...,c55

covariance row-major in the order (x, y, z, rot_x, rot_y, rot_z), position in
the left camera frame, rotation as a small left-perturbation rotation vector.
TUM (``FILE.tum``): ``t x y z qx qy qz qw``, no header, valid poses only, one
file per body (``FILE.tum`` for one body, else ``FILE.<body>.tum``).

Writers flush every row: a crash loses nothing already tracked.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.io.files import WholeFrameFiles, csv_text, read_csv_rows, read_text

POSE_COLUMNS = ["t", "body", "x", "y", "z", "qx", "qy", "qz", "qw"]
COVARIANCE_COLUMNS = [f"c{i}{j}" for i in range(6) for j in range(6)]
CSV_COLUMNS = [*POSE_COLUMNS, "valid", *COVARIANCE_COLUMNS]
#: ``--out -``: CSV on standard output
STDOUT = "-"


class PoseLike(Protocol):
    """What the writers read of a pose (read-only: a frozen :class:`~mmtrack.estimate.PoseEstimate` is one)."""

    @property
    def body(self) -> str: ...

    @property
    def t(self) -> float: ...

    @property
    def position(self) -> np.ndarray: ...

    @property
    def quaternion(self) -> np.ndarray: ...

    @property
    def covariance(self) -> np.ndarray: ...

    @property
    def valid(self) -> bool: ...


class PoseWriter(Protocol):
    """A destination of estimates: a pose file (:class:`PoseSink`), a bag (``BagPoseSink``), a publisher."""

    def write(self, estimates: Iterable[PoseLike]) -> None: ...

    def close(self) -> None: ...


@dataclass
class PoseTrack:
    """A time series of one body's poses.

    Attributes:
        body: body name.
        t: (N,) seconds.
        position: (N, 3) metres.
        quaternion: (N, 4) (qx, qy, qz, qw).
        valid: (N,) bool.
        covariance: (N, 6, 6) or None when the file had none.
    """

    body: str
    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    valid: np.ndarray
    covariance: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    def select(self, mask: np.ndarray) -> PoseTrack:
        cov = self.covariance[mask] if self.covariance is not None else None
        return PoseTrack(self.body, self.t[mask], self.position[mask], self.quaternion[mask], self.valid[mask], cov)


def _fmt(value: float) -> str:
    return repr(float(value))


class PoseSink:
    """Writes estimates to ``path`` in the format its ending (or ``fmt``) names."""

    def __init__(self, path: str | Path, bodies: Sequence[str], fmt: str | None = None) -> None:
        self.path = Path(path)
        self.to_stdout = str(path) == STDOUT
        self.format = fmt or ("tum" if self.path.suffix.lower() == ".tum" else "csv")
        if self.format not in ("csv", "tum"):
            raise MmtrackError(f"unknown pose format {self.format!r}; use csv or tum")
        if self.to_stdout and self.format != "csv":
            raise MmtrackError("standard output ('-') takes CSV; TUM needs a file per body")
        self.bodies = list(bodies)
        if self.to_stdout:
            self._files = WholeFrameFiles(self.path, {}, stream=sys.stdout)
        elif self.format == "csv":
            self._files = WholeFrameFiles(self.path, {"": self.path})
        else:
            self._files = WholeFrameFiles(self.path, {body: self.tum_path(body) for body in self.bodies})
        if self.format == "csv":
            self._files.put({"": csv_text([CSV_COLUMNS])}, frame=False)

    def tum_path(self, body: str) -> Path:
        if len(self.bodies) == 1:
            return self.path if self.path.suffix else self.path.with_suffix(".tum")
        stem = self.path.with_suffix("") if self.path.suffix.lower() == ".tum" else self.path
        return stem.parent / f"{stem.name}.{body}.tum"

    @property
    def paths(self) -> list[Path]:
        if self.to_stdout:
            return []
        return [self.path] if self.format == "csv" else [self.tum_path(b) for b in self.bodies]

    def write(self, estimates: Iterable[PoseLike]) -> None:
        """One frame's estimates, written whole or not at all (see :class:`WholeFrameFiles`)."""
        texts: dict[str, list[str]] = {}
        rows = []
        for e in estimates:
            if self.format == "csv":
                cov = np.asarray(e.covariance, dtype=np.float64).reshape(36)
                rows.append([_fmt(e.t), e.body, *map(_fmt, e.position), *map(_fmt, e.quaternion),
                             int(bool(e.valid)), *map(_fmt, cov)])
            elif e.valid and e.body in self.bodies:
                texts.setdefault(e.body, []).append(" ".join(map(_fmt, [e.t, *e.position, *e.quaternion])) + "\n")
        self._files.put({"": csv_text(rows)} if self.format == "csv" else {k: "".join(v) for k, v in texts.items()})

    @property
    def frames(self) -> int:
        return self._files.frames

    def close(self) -> None:
        self._files.close()

    def __enter__(self) -> PoseSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_truth_csv(path: str | Path, rows: Iterable[tuple[float, str, np.ndarray, np.ndarray]]) -> None:
    """Truth file: ``t,body,x,y,z,qx,qy,qz,qw``, one row per body per frame."""
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(POSE_COLUMNS)
        for t, body, position, quaternion in rows:
            writer.writerow([_fmt(t), body, *map(_fmt, position), *map(_fmt, quaternion)])


def _float(path: Path, line: int, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputFileError(path, f"line {line}: {text!r} is not a number") from None
    return value


def read_pose_csv(path: str | Path) -> dict[str, PoseTrack]:
    """Read a pose CSV (ours, or a truth file without valid/covariance) by body."""
    path = Path(path)
    rows = read_csv_rows(path)
    if not rows:
        raise InputFileError(path, "empty file")
    header = [c.strip() for c in rows[0]]
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise InputFileError(path, f"header lacks column '{missing[0]}' (expected {','.join(POSE_COLUMNS)}...)")
    index = {name: header.index(name) for name in header}
    has_cov = all(c in index for c in COVARIANCE_COLUMNS)
    data: dict[str, list] = {}
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) < len(header):
            raise InputFileError(path, f"line {line}: {len(row)} columns, header has {len(header)}")
        body = row[index["body"]]
        values = [_float(path, line, row[index[c]]) for c in ("t", "x", "y", "z", "qx", "qy", "qz", "qw")]
        valid = bool(int(_float(path, line, row[index["valid"]]))) if "valid" in index else True
        cov = [_float(path, line, row[index[c]]) for c in COVARIANCE_COLUMNS] if has_cov else None
        data.setdefault(body, []).append((values, valid, cov))
    tracks = {}
    for body, entries in data.items():
        table = np.array([e[0] for e in entries])
        covariance = np.array([e[2] for e in entries]).reshape(-1, 6, 6) if has_cov else None
        tracks[body] = PoseTrack(body, table[:, 0], table[:, 1:4], table[:, 4:8],
                                 np.array([e[1] for e in entries]), covariance)
    return tracks


def read_tum(path: str | Path, body: str | None = None) -> PoseTrack:
    """Read a TUM trajectory (``t x y z qx qy qz qw``; '#' comments allowed)."""
    path = Path(path)
    lines = read_text(path).splitlines()
    values = []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.replace(",", " ").split()
        if len(parts) != 8:
            raise InputFileError(path, f"line {number}: expected 8 values 't x y z qx qy qz qw', got {len(parts)}")
        values.append([_float(path, number, p) for p in parts])
    if not values:
        raise InputFileError(path, "no poses")
    array = np.array(values)
    name = body or path.stem.split(".")[-1]
    return PoseTrack(name, array[:, 0], array[:, 1:4], array[:, 4:8], np.ones(len(array), dtype=bool))
