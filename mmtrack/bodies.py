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

import numba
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

    @cached_property
    def distances(self) -> np.ndarray:
        """(M, M) pairwise marker distances (read-only: kept, since every identification asks for them)."""
        diff = self.markers[:, None, :] - self.markers[None, :, :]
        distances = np.linalg.norm(diff, axis=2)
        distances.flags.writeable = False
        return distances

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
    free = np.flatnonzero(allowed).astype(np.int64)
    chosen, rms = _assignment_leaves(np.ascontiguousarray(model, dtype=np.float64),
                                     np.ascontiguousarray(observed, dtype=np.float64),
                                     np.ascontiguousarray(tolerance, dtype=np.float64), free, int(min_markers),
                                     int(max_visits))
    maximal = [(np.flatnonzero(row >= 0).tolist(), row[row >= 0].tolist(), float(value))
               for row, value in zip(chosen, rms, strict=True)]
    maximal.sort(key=lambda leaf: (-len(leaf[0]), leaf[2]))
    return maximal[:limit]


@numba.njit(cache=True, nogil=True)
def _assignment_leaves(expected: np.ndarray, distances: np.ndarray, tolerances: np.ndarray, free: np.ndarray,
                       min_markers: int, max_visits: int) -> tuple[np.ndarray, np.ndarray]:
    """The depth-first search of :func:`candidate_assignments`, compiled, its recursion kept as a stack.

    Level k decides model marker k: each free point in turn (if unused and its distances to the points chosen
    at the levels above agree with the model's), then skipping the marker (if enough levels remain to reach
    ``min_markers``). Leaves come in the order the recursive search visits them and a visit is counted per
    node entered, so the bound of ``max_visits`` stops it where that did. Returns (L, M) the point of each
    marker (-1: skipped) and (L,) the distance RMS of each leaf with at least ``min_markers`` markers that is
    not contained in another (a subset of its marker-point pairs), in the order found.
    In Python the search cost ~50 us a body and frame for four markers and points, and grows with clutter.
    """
    m, options = expected.shape[0], free.shape[0]
    chosen = np.full(m, -1, np.int64)
    next_option = np.zeros(m + 1, np.int64)  # per level: points 0..options-1, then the skip, then done
    squared = np.zeros(m + 1)
    count = np.zeros(m + 1, np.int64)  # markers chosen above each level
    used = np.zeros(distances.shape[0], np.bool_)
    leaves = np.empty((16, m), np.int64)
    rms = np.empty(16)
    found = 0
    visits = 1
    level = 0
    while level >= 0 and visits <= max_visits:
        if level == m:
            if count[m] >= min_markers:
                if found == leaves.shape[0]:
                    leaves = np.concatenate((leaves, np.empty_like(leaves)))
                    rms = np.concatenate((rms, np.empty_like(rms)))
                leaves[found] = chosen
                rms[found] = np.sqrt(squared[m] / (count[m] * (count[m] - 1) / 2))
                found += 1
            level -= 1
            continue
        if chosen[level] >= 0:  # back from the subtree of this level's last choice
            used[chosen[level]] = False
            chosen[level] = -1
        option = next_option[level]
        next_option[level] = option + 1
        if option < options:
            p = free[option]
            if used[p]:
                continue
            total = squared[level]
            agrees = True
            for marker in range(level):
                point = chosen[marker]
                if point < 0:
                    continue
                error = distances[p, point] - expected[level, marker]
                if abs(error) > tolerances[p, point]:
                    agrees = False
                    break
                total += error * error
            if not agrees:
                continue
            chosen[level] = p
            used[p] = True
            squared[level + 1] = total
            count[level + 1] = count[level] + 1
        elif option == options and count[level] + (m - level - 1) >= min_markers:
            squared[level + 1] = squared[level]
            count[level + 1] = count[level]
        else:
            level -= 1
            continue
        visits += 1
        level += 1
        next_option[level] = 0
    maximal = np.ones(found, np.bool_)  # not contained in another leaf: each of its pairs is the other's too
    for a in range(found):
        for b in range(found):
            if a == b:
                continue
            contained, smaller = True, False
            for k in range(m):
                if leaves[a, k] >= 0 and leaves[a, k] != leaves[b, k]:
                    contained = False
                    break
                smaller = smaller or (leaves[a, k] < 0 and leaves[b, k] >= 0)
            if contained and smaller:
                maximal[a] = False
                break
    return leaves[:found][maximal], rms[:found][maximal]


def distance_tolerance(points: np.ndarray, tolerance: float, covariance: np.ndarray | None = None,
                       sigmas: float = 4.0) -> np.ndarray:
    """(N, N) tolerance on each observed pairwise distance: ``max(tolerance, sigmas * sigma_d)``.

    ``sigma_d^2 = u^T (C_a + C_b) u`` is the first-order variance of the
    distance between points a and b along their unit direction u: far
    markers triangulate with depth errors of centimetres, near ones with
    fractions of a millimetre, and one fixed tolerance cannot serve both.
    """
    return pairwise_distances(points, tolerance, covariance, sigmas)[1]


def pairwise_distances(points: np.ndarray, tolerance: float, covariance: np.ndarray | None = None,
                       sigmas: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, N) distances between the points, and the tolerance of each (:func:`distance_tolerance`)."""
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if covariance is None:
        n = len(points)
        return _distances(points), np.full((n, n), float(tolerance))
    return _distances_and_tolerances(points, np.ascontiguousarray(covariance, dtype=np.float64), float(tolerance),
                                     float(sigmas))


@numba.njit(cache=True, nogil=True)
def _distances(points: np.ndarray) -> np.ndarray:
    n = points.shape[0]
    out = np.zeros((n, n))
    for a in range(n):
        for b in range(n):
            d0, d1, d2 = points[a, 0] - points[b, 0], points[a, 1] - points[b, 1], points[a, 2] - points[b, 2]
            out[a, b] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return out


@numba.njit(cache=True, nogil=True)
def _distances_and_tolerances(points: np.ndarray, covariance: np.ndarray, tolerance: float,
                              sigmas: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pairwise_distances` with covariances, compiled: numpy's broadcasts and einsum over a few points
    cost ~60 us of each identification. The arithmetic is numpy's, in its order (the same bits, NaN included)."""
    n = points.shape[0]
    distances = _distances(points)
    tolerances = np.full((n, n), tolerance)
    if n < 2:
        return distances, tolerances
    unit = np.empty(3)
    for a in range(n):
        for b in range(n):
            norm = distances[a, b]
            scale = norm if not norm < 1e-12 else 1e-12
            for i in range(3):
                unit[i] = (points[a, i] - points[b, i]) / scale
            variance = 0.0
            for i in range(3):
                for j in range(3):
                    variance += unit[i] * (covariance[a, i, j] + covariance[b, i, j]) * unit[j]
            value = sigmas * np.sqrt(variance if not variance < 0.0 else 0.0)
            if not value <= tolerances[a, b]:
                tolerances[a, b] = value
    return distances, tolerances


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
    observed, tolerances = pairwise_distances(points, tolerance, covariance, sigmas)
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
