"""Rigid bodies made of markers, and identifying triangulated points as their markers.

A body is known only by the distances between its markers: distances do not
depend on the pose, so a set of triangulated points is assigned to a body's
markers by finding the subset and ordering whose pairwise distances agree with
the model within a tolerance. The paper's search (match the longest edge of a
scalene triangle) is the three-marker case of this.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml

from mmtrack.errors import InputFileError, hint
from mmtrack.io.files import read_yaml

#: default tolerance on a pairwise distance when identifying markers, metres
DEFAULT_DISTANCE_TOLERANCE = 0.006


@dataclass(frozen=True)
class BodyModel:
    """One rigid body.

    Attributes:
        name: unique name, used in outputs.
        id: unique integer id.
        markers: (M, 3) marker centres in the body frame, metres (M >= 3, not collinear).
        marker_diameter: metres.
        marker_type: ``"disc"`` (flat retroreflective sheet) or ``"sphere"``.
        normal: (3,) body-frame outward normal of flat discs (towards the cameras).
        marker_sigma: (M, 3) per-marker standard deviations along the body axes, metres, where the
            file gives them (``mmtrack bodies define/refine`` write them); None: the smoother's
            ``landmark_sigma`` for every marker.
    """

    name: str
    id: int
    markers: np.ndarray
    marker_diameter: float
    marker_type: str = "disc"
    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)
    marker_sigma: np.ndarray | None = None

    @property
    def distances(self) -> np.ndarray:
        """(M, M) pairwise marker distances."""
        diff = self.markers[:, None, :] - self.markers[None, :, :]
        return np.linalg.norm(diff, axis=2)

    def __len__(self) -> int:
        return len(self.markers)

    @cached_property
    def kernel_markers(self) -> np.ndarray:
        """``markers`` as contiguous float64, for the compiled kernels."""
        return np.ascontiguousarray(self.markers, dtype=np.float64)

    @cached_property
    def kernel_normal(self) -> np.ndarray:
        return np.asarray(self.normal, dtype=np.float64).reshape(3)


def _congruent_subset(small: np.ndarray, large: np.ndarray, tolerance: float) -> bool:
    """Whether some ordering of a subset of ``large``'s markers has ``small``'s distances.

    Depth first: ``small``'s markers are matched one at a time to unused markers
    of ``large`` whose distances to every marker matched so far agree within
    ``tolerance``, backtracking at the first disagreement. Trying every ordering
    instead costs n!/(n-m)! (40 s for two 10-marker bodies); distinct bodies
    disagree by the second or third marker, so this visits about n^2 nodes.
    """
    d_small = np.linalg.norm(small[:, None] - small[None], axis=2).tolist()
    d_large = np.linalg.norm(large[:, None] - large[None], axis=2).tolist()
    m, n = len(small), len(large)
    chosen: list[int] = []

    def extend(k: int) -> bool:
        if k == m:
            return True
        for candidate in range(n):
            if candidate in chosen:
                continue
            row = d_large[candidate]
            if all(abs(row[chosen[j]] - d_small[k][j]) <= tolerance for j in range(k)):
                chosen.append(candidate)
                if extend(k + 1):
                    return True
                chosen.pop()
        return False

    return extend(0)


def check_distinguishable(bodies: Sequence[BodyModel], tolerance: float, source: str | Path = "bodies") -> None:
    """Refuse bodies whose marker geometry cannot be told apart.

    Two bodies clash when the smaller one is congruent, within ``tolerance``, to
    the larger one or to a subset of its markers: a view of either would then be
    identified as both (a body seen with markers missing looks like its subset).
    """
    for a, b in itertools.combinations(bodies, 2):
        small, large = (a, b) if len(a) <= len(b) else (b, a)
        if _congruent_subset(small.markers, large.markers, tolerance):
            what = (
                "the same marker geometry" if len(a) == len(b) else f"'{small.name}' matches markers of '{large.name}'"
            )
            raise InputFileError(
                source, f"bodies '{a.name}' and '{b.name}' cannot be told apart ({what} within {tolerance * 1000:g} mm)"
            )


def _parse_body(path: Path, index: int, entry: object) -> BodyModel:
    where = f"bodies[{index}]"
    if not isinstance(entry, dict):
        raise InputFileError(path, f"{where} must be a mapping with name, id, marker_diameter, markers")
    known = {"name", "id", "marker_diameter", "markers", "marker_type", "normal", "marker_sigma"}
    unknown = sorted(set(entry) - known)
    if unknown:
        raise InputFileError(path, f"{where}: unknown key '{unknown[0]}' (known: {', '.join(sorted(known))})")
    for key in ("name", "id", "marker_diameter", "markers"):
        if key not in entry:
            raise InputFileError(path, f"{where}: missing key '{key}'")
    name = entry["name"]
    if not isinstance(name, str) or not name or any(ch.isspace() or ch in ",/" for ch in name):
        raise InputFileError(path, f"{where}.name must be a non-empty word without spaces, commas or slashes")
    body_id = entry["id"]
    if not isinstance(body_id, int) or isinstance(body_id, bool):
        raise InputFileError(path, f"{where}.id must be an integer, got {body_id!r}")
    diameter = entry["marker_diameter"]
    if not isinstance(diameter, (int, float)) or isinstance(diameter, bool) or not 0 < diameter < 1:
        raise InputFileError(
            path, f"{where}.marker_diameter must be a positive number of metres below 1, got {diameter!r}"
        )
    try:
        markers = np.asarray(entry["markers"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputFileError(path, f"{where}.markers must be a list of [x, y, z]") from None
    if markers.ndim != 2 or markers.shape[1] != 3:
        raise InputFileError(path, f"{where}.markers must be a list of [x, y, z], got shape {markers.shape}")
    if len(markers) < 3:
        raise InputFileError(path, f"{where} ('{name}') has {len(markers)} markers; at least 3 are needed")
    if not np.all(np.isfinite(markers)):
        raise InputFileError(path, f"{where}.markers has non-finite values")
    centred = markers - markers.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[1] < 1e-3 * max(singular[0], 1e-12) or singular[0] < 1e-6:
        raise InputFileError(path, f"{where} ('{name}'): markers are collinear; a pose needs a triangle")
    separation = np.linalg.norm(markers[:, None] - markers[None], axis=2) + np.eye(len(markers))
    if separation.min() < diameter:
        raise InputFileError(path, f"{where} ('{name}'): two markers closer than their diameter")
    marker_type = entry.get("marker_type", "disc")
    if marker_type not in ("disc", "sphere"):
        raise InputFileError(path, f"{where}.marker_type must be 'disc' or 'sphere', got {marker_type!r}")
    try:
        normal = np.asarray(entry.get("normal", (0.0, 0.0, -1.0)), dtype=np.float64)
    except (TypeError, ValueError):
        raise InputFileError(path, f"{where}.normal must be a non-zero [x, y, z], got {entry['normal']!r}") from None
    if normal.shape != (3,) or not np.isfinite(normal).all() or np.linalg.norm(normal) == 0:
        raise InputFileError(path, f"{where}.normal must be a non-zero [x, y, z]")
    normal = normal / np.linalg.norm(normal)
    marker_sigma = None
    if "marker_sigma" in entry:
        try:
            marker_sigma = np.asarray(entry["marker_sigma"], dtype=np.float64)
        except (TypeError, ValueError):
            marker_sigma = np.zeros(0)
        if marker_sigma.shape != markers.shape or not np.all(np.isfinite(marker_sigma)) or np.any(marker_sigma <= 0):
            raise InputFileError(path, f"{where}.marker_sigma must list a positive [sx, sy, sz] in metres for each of "
                                       f"the {len(markers)} markers")
    return BodyModel(
        name=name, id=body_id, markers=markers, marker_diameter=float(diameter), marker_type=marker_type,
        normal=(float(normal[0]), float(normal[1]), float(normal[2])), marker_sigma=marker_sigma,
    )


def load_bodies(path: str | Path, tolerance: float = DEFAULT_DISTANCE_TOLERANCE) -> list[BodyModel]:
    """Load ``bodies.yaml``; refuse malformed bodies and bodies that cannot be told apart."""
    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict) or not isinstance(data.get("bodies"), list) or not data["bodies"]:
        raise InputFileError(path, "expected a mapping with a non-empty list 'bodies'")
    unknown = sorted(set(data) - {"bodies"})
    if unknown:
        hint(path, f"unknown top-level key '{unknown[0]}' ignored (the file holds a list 'bodies')")
    bodies = [_parse_body(path, i, entry) for i, entry in enumerate(data["bodies"])]
    for body in bodies:
        extent = float(np.abs(body.markers).max())
        if extent > 2.0:
            hint(path, f"body '{body.name}' has a marker {extent:g} m from its origin: body files are in metres — "
                       "are its markers in millimetres?")
    for attr in ("name", "id"):
        values = [getattr(b, attr) for b in bodies]
        duplicates = sorted({v for v in values if values.count(v) > 1}, key=str)
        if duplicates:
            raise InputFileError(path, f"two bodies share the {attr} {duplicates[0]!r}")
    check_distinguishable(bodies, tolerance, path)
    return bodies


def save_bodies(bodies: Sequence[BodyModel], path: str | Path) -> None:
    entries = []
    for body in bodies:
        entry = {
            "name": body.name, "id": int(body.id), "marker_diameter": float(body.marker_diameter),
            "markers": [[float(v) for v in m] for m in body.markers],
        }
        if body.marker_type != "disc":
            entry["marker_type"] = body.marker_type
        if tuple(body.normal) != (0.0, 0.0, -1.0):
            entry["normal"] = [float(v) for v in body.normal]
        if body.marker_sigma is not None:
            entry["marker_sigma"] = [[float(f"{v:.3g}") for v in m] for m in body.marker_sigma]
        entries.append(entry)
    Path(path).write_text(yaml.safe_dump({"bodies": entries}, default_flow_style=None, sort_keys=False))


@dataclass(frozen=True)
class BodyMatch:
    """Triangulated points identified as markers of one body.

    Attributes:
        body: the body model.
        marker_index: (K,) which of the body's markers were found (K >= 3).
        point_index: (K,) the index of the point each one is.
        distance_rms: RMS disagreement of the pairwise distances with the model, metres.
    """

    body: BodyModel
    marker_index: np.ndarray
    point_index: np.ndarray
    distance_rms: float


def candidate_assignments(model: np.ndarray, observed: np.ndarray, allowed: np.ndarray, tolerance: np.ndarray,
                          min_markers: int, limit: int, max_visits: int = 20000) -> list[tuple[list[int], list[int],
                                                                                            float]]:
    """Every maximal injective map of model markers to points that the distance tolerances allow.

    Depth-first over the model's markers: each is either given an unused
    point whose distances to every point chosen so far agree with the model
    within ``tolerance`` ((N, N), per pair of observed points), or skipped while
    enough markers remain to reach ``min_markers``. Every leaf with at least
    ``min_markers`` markers is kept (no early exit at the first complete one:
    at long range several pass), then the assignments contained in another (the
    same markers seen with fewer points) are dropped. Bounded: at most ``max_visits`` search nodes, and the ``limit``
    assignments with the most markers, then the smallest distance RMS, are
    returned as ``(markers, points, distance_rms)``.
    """
    m = len(model)
    distances, tolerances, expected = observed.tolist(), tolerance.tolist(), model.tolist()
    free = [int(i) for i in np.flatnonzero(allowed)]
    leaves: list[tuple[list[int], list[int], float]] = []
    visits = [0]

    def search(k: int, markers: list[int], points: list[int], squared: float) -> None:
        visits[0] += 1
        if visits[0] > max_visits:
            return
        if k == m:
            if len(markers) >= min_markers:
                pairs = len(markers) * (len(markers) - 1) / 2
                leaves.append((list(markers), list(points), float(np.sqrt(squared / pairs))))
            return
        row_expected = expected[k]
        for p in free:
            if p in points:
                continue
            row, limit_row = distances[p], tolerances[p]
            total = squared
            for marker, point in zip(markers, points, strict=True):
                error = row[point] - row_expected[marker]
                if abs(error) > limit_row[point]:
                    break
                total += error * error
            else:
                markers.append(k)
                points.append(p)
                search(k + 1, markers, points, total)
                markers.pop()
                points.pop()
        if len(markers) + (m - k - 1) >= min_markers:
            search(k + 1, markers, points, squared)

    search(0, [], [], 0.0)
    pairs_of = [set(zip(markers, points, strict=True)) for markers, points, _ in leaves]
    maximal = [leaf for leaf, pairs in zip(leaves, pairs_of, strict=True)
               if not any(pairs < other for other in pairs_of)]
    maximal.sort(key=lambda leaf: (-len(leaf[0]), leaf[2]))
    return maximal[:limit]


def distance_tolerance(points: np.ndarray, tolerance: float, covariance: np.ndarray | None = None,
                       sigmas: float = 4.0) -> np.ndarray:
    """(N, N) tolerance on each observed pairwise distance: ``max(tolerance, sigmas * sigma_d)``.

    ``sigma_d^2 = u^T (C_a + C_b) u`` is the first-order variance of the
    distance between points a and b along their unit direction u: far
    markers triangulate with depth errors of centimetres, near ones with
    fractions of a millimetre, and one fixed tolerance cannot serve both.
    """
    n = len(points)
    out = np.full((n, n), float(tolerance))
    if covariance is None or n < 2:
        return out
    diff = points[:, None] - points[None]
    unit = diff / np.maximum(np.linalg.norm(diff, axis=2, keepdims=True), 1e-12)
    summed = covariance[:, None] + covariance[None]
    variance = np.einsum("abi,abij,abj->ab", unit, summed, unit)
    return np.maximum(out, sigmas * np.sqrt(np.maximum(variance, 0.0)))


def identify_bodies(bodies: Sequence[BodyModel], points: np.ndarray, tolerance: float = DEFAULT_DISTANCE_TOLERANCE,
                    min_markers: int = 3, covariance: np.ndarray | None = None,
                    sigmas: float = 4.0) -> list[BodyMatch]:
    """Assign triangulated points to the markers of every body at once.

    Each body's best assignment is found among the points not yet taken; the
    body whose assignment is best (most markers, then smallest distance
    error) takes its points first, and the others are searched again without
    them, so that two bodies never share a point. Extra points (glints) are
    left over; missing markers are allowed while at least ``min_markers`` of a
    body are seen. With the points' covariances the tolerance of each distance
    grows with its uncertainty (:func:`distance_tolerance`).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    observed = np.linalg.norm(points[:, None] - points[None], axis=2)
    tolerances = distance_tolerance(points, tolerance, covariance, sigmas)
    free = np.ones(len(points), dtype=bool)
    remaining = list(bodies)
    found: list[BodyMatch] = []
    while remaining and free.sum() >= min_markers:
        candidates = []
        for body in remaining:
            found_for_body = candidate_assignments(body.distances, observed, free, tolerances, min_markers, limit=1)
            if found_for_body:
                result = found_for_body[0]
                candidates.append(((len(result[0]), -result[2]), body, result))
        if not candidates:
            break
        _, body, (markers, chosen, rms) = max(candidates, key=lambda c: c[0])
        found.append(BodyMatch(body, np.array(markers), np.array(chosen), rms))
        free[chosen] = False
        remaining.remove(body)
    return found
