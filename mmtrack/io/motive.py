"""OptiTrack Motive CSV exports: read rigid bodies and markers, write the same layout.

A Motive export (format 1.21 to 1.23+) has a metadata row, then four label rows
above the column header ``Frame,Time,...``: the column *type* (``Rigid Body``,
``Rigid Body Marker``, ``Marker``), the *name*, the *ID*, and the *quantity*
(``Rotation``, ``Position``, ``Marker Quality``, ``Error Per Marker``). Occluded
samples are empty cells. Quaternions are (X, Y, Z, W).
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmtrack.errors import InputFileError
from mmtrack.io.files import read_csv_rows
from mmtrack.io.poses import PoseTrack

_UNITS = {"meters": 1.0, "metres": 1.0, "centimeters": 0.01, "millimeters": 0.001}


@dataclass
class MotiveTake:
    """What a Motive CSV holds.

    Attributes:
        metadata: the first row's key/value pairs.
        frame_rate: export frame rate, Hz.
        frame: (N,) frame numbers; t: (N,) seconds from the take's start.
        rigid_bodies: name -> pose track (``valid`` False where Motive lost it).
        markers: name -> (N, 3) positions in metres, NaN where occluded. Rigid
            body markers as measured are named ``"<body>:<marker>"``.
    """

    metadata: dict[str, str]
    frame_rate: float
    frame: np.ndarray
    t: np.ndarray
    rigid_bodies: dict[str, PoseTrack] = field(default_factory=dict)
    markers: dict[str, np.ndarray] = field(default_factory=dict)


def _cell(text: str) -> float:
    text = text.strip()
    return float(text) if text else np.nan


def read_motive_csv(path: str | Path) -> MotiveTake:
    path = Path(path)
    rows = read_csv_rows(path, encoding="utf-8-sig")
    if not rows or not rows[0] or rows[0][0].strip() != "Format Version":
        raise InputFileError(path, "not a Motive CSV export (first cell is not 'Format Version')")
    first = rows[0]
    metadata = {first[i].strip(): first[i + 1].strip() for i in range(0, len(first) - 1, 2)}
    if metadata.get("Rotation Type", "Quaternion").lower() != "quaternion":
        raise InputFileError(path, f"rotation type {metadata['Rotation Type']!r}; export with Rotation Type Quaternion")
    scale = _UNITS.get(metadata.get("Length Units", "Meters").lower())
    if scale is None:
        raise InputFileError(path, f"unknown length unit {metadata.get('Length Units')!r}")
    header_row = next((i for i, r in enumerate(rows) if r and r[0].strip() == "Frame"), None)
    if header_row is None or header_row < 4:
        raise InputFileError(path, "no 'Frame,Time,...' column header with the four label rows above it")
    types, names, quantities, axes = (rows[header_row - k] for k in (4, 3, 1, 0))
    body_rows = [r for r in rows[header_row + 1 :] if r and any(c.strip() for c in r)]
    if not body_rows:
        raise InputFileError(path, "no data rows")
    width = len(axes)
    try:
        table = np.array([[_cell(c) for c in (r + [""] * width)[:width]] for r in body_rows])
    except ValueError as exc:
        raise InputFileError(path, f"a data cell is not a number ({exc})") from None
    columns: dict[tuple[str, str, str], dict[str, int]] = {}
    for index in range(2, width):
        kind = types[index].strip() if index < len(types) else ""
        name = names[index].strip() if index < len(names) else ""
        quantity = quantities[index].strip() if index < len(quantities) else ""
        axis = axes[index].strip()
        if kind and name and axis:
            columns.setdefault((kind, name, quantity), {})[axis] = index
    take = MotiveTake(metadata, float(metadata.get("Export Frame Rate", metadata.get("Capture Frame Rate", "nan"))),
                      table[:, 0].astype(int), table[:, 1])
    for (kind, name, quantity), axis_index in columns.items():
        xyz = [axis_index.get(a) for a in ("X", "Y", "Z")]
        if kind == "Rigid Body" and quantity == "Rotation":
            position_columns = columns.get((kind, name, "Position"), {})
            rotation = table[:, [axis_index[a] for a in ("X", "Y", "Z", "W")]]
            position = table[:, [position_columns[a] for a in ("X", "Y", "Z")]] * scale
            valid = np.all(np.isfinite(rotation), axis=1) & np.all(np.isfinite(position), axis=1)
            take.rigid_bodies[name] = PoseTrack(name, take.t.copy(), position, rotation, valid)
        elif kind == "Marker" and quantity == "Position" and None not in xyz:
            take.markers[name] = table[:, [i for i in xyz if i is not None]] * scale
    return take


def write_motive_csv(path: str | Path, t: np.ndarray, bodies: Mapping[str, tuple[np.ndarray, np.ndarray]],
                     frame_rate: float, take_name: str = "mmtrack simulation") -> None:
    """Write rigid-body poses in Motive's 1.21 layout (metres, quaternion).

    ``bodies`` maps a name to ((N, 3) positions, (N, 4) xyzw quaternions); NaN
    rows are written as empty cells, as Motive writes occluded samples.
    """
    n = len(t)
    meta = ["Format Version", "1.21", "Take Name", take_name, "Capture Frame Rate", f"{frame_rate:.6f}",
            "Export Frame Rate", f"{frame_rate:.6f}", "Total Frames in Take", str(n),
            "Total Exported Frames", str(n), "Rotation Type", "Quaternion", "Length Units", "Meters",
            "Coordinate Space", "Global"]
    types, names, ids, quantities, axes = ["", ""], ["", ""], ["", ""], ["", ""], ["Frame", "Time"]
    for number, name in enumerate(bodies, start=1):
        for quantity, labels in (("Rotation", "XYZW"), ("Position", "XYZ")):
            for label in labels:
                types.append("Rigid Body")
                names.append(name)
                ids.append(str(number))
                quantities.append(quantity)
                axes.append(label)
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerows([meta, [], types, names, ids, quantities, axes])
        for k in range(n):
            row = [str(k), f"{t[k]:.6f}"]
            for position, quaternion in bodies.values():
                for value in (*quaternion[k], *position[k]):
                    row.append("" if not np.isfinite(value) else f"{value:.6f}")
            writer.writerow(row)
