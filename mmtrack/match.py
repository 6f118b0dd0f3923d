"""Blobs of the left and right image → stereo pairs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
from scipy.optimize import linear_sum_assignment

from mmtrack.detect import Blobs
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig

#: the assignment's cost of a pair outside the gates (never chosen while a gated pair is free)
NOT_A_PAIR = 1e6


@fast_init
@dataclass(frozen=True)
class StereoMatches:
    """Matched detections of one frame (the boundary type of this stage).

    Attributes:
        uv_left, uv_right: (N, 2) raw (distorted) pixel centres of each pair.
        left_index, right_index: (N,) indices into the frame's left/right blobs.
        radius_px: (N,) mean of the two blobs' radii, pixels.
        cost: (N,) the matcher's cost of each pair (Sampson distance in px, or
            Algorithm 1's geometry error).
        unmatched_left, unmatched_right: indices of blobs left without a partner.
        ambiguous: True when the matcher could not decide (Algorithm 1's outcome).
        epipolar_offset: (N,) rectified-row offset the matcher learned for each
            pair (the rig's residual rectification error there); triangulation
            removes it. Zero for a perfectly calibrated rig.
    """

    uv_left: np.ndarray
    uv_right: np.ndarray
    left_index: np.ndarray
    right_index: np.ndarray
    radius_px: np.ndarray
    cost: np.ndarray
    unmatched_left: np.ndarray
    unmatched_right: np.ndarray
    ambiguous: bool = False
    epipolar_offset: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.uv_left)


@dataclass(frozen=True)
class MatcherConfig:
    """Settings of stereo correspondence (``matching:`` in tracker.yaml)."""

    method: str = "epipolar"  # "epipolar" or "paper" (Algorithm 1)
    max_epipolar_px: float = 2.0  # gate on the rectified row difference, once the rig's offset is learned
    rectification_tolerance_px: float = 15.0  # how far off the rig's rectification may be (first frames' gate)
    learn_rectification: bool = True  # learn the residual row offset from accepted matches
    learning_window: int = 3000  # matches kept for that fit (long: it must span the image and depths)
    min_depth: float = 0.1  # m: the working range, as disparity bounds (two markers on one row can
    max_depth: float = 8.0  # otherwise be paired crosswise, one pair far beyond any marker's reach)
    radius_weight: float = 0.2  # cost per pixel of radius difference (tie-breaker between candidates)
    max_geometry_error_px: float = 40.0  # Algorithm 1: the largest relative-geometry error accepted
    tie_tolerance_px: float = 1e-6  # Algorithm 1: equal errors for competing pairs are ambiguous


def _empty(n_left: int, n_right: int, ambiguous: bool = False) -> StereoMatches:
    return StereoMatches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), np.zeros(0),
                         np.zeros(0), np.arange(n_left), np.arange(n_right), ambiguous)


def _index_arrays(pairs: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) index pairs as their left and right index arrays."""
    return np.array([i for i, _ in pairs], dtype=int), np.array([j for _, j in pairs], dtype=int)


def _matches(blobs_left: Blobs, blobs_right: Blobs, left_index: np.ndarray, right_index: np.ndarray,
             costs: list[float] | np.ndarray, ambiguous: bool = False,
             offsets: np.ndarray | None = None) -> StereoMatches:
    left_index, right_index = np.asarray(left_index, dtype=int), np.asarray(right_index, dtype=int)
    free_left = np.ones(len(blobs_left), dtype=bool)
    free_right = np.ones(len(blobs_right), dtype=bool)
    free_left[left_index] = False
    free_right[right_index] = False
    return StereoMatches(
        uv_left=blobs_left.uv[left_index].reshape(-1, 2),
        uv_right=blobs_right.uv[right_index].reshape(-1, 2),
        left_index=left_index,
        right_index=right_index,
        radius_px=0.5 * (blobs_left.radius[left_index] + blobs_right.radius[right_index]),
        cost=np.asarray(costs, dtype=np.float64),
        unmatched_left=np.flatnonzero(free_left),
        unmatched_right=np.flatnonzero(free_right),
        ambiguous=ambiguous,
        epipolar_offset=np.zeros(len(left_index)) if offsets is None else np.asarray(offsets, dtype=np.float64),
    )


@dataclass(frozen=True)
class LinearRowOffset:
    """The right camera's residual rectified-row offset the epipolar matcher has learned, at one moment::

        dy = c0 + c1 (u / W - 1/2) + c2 (v / H - 1/2) + c3 d / W

    for a pair at rectified left pixel (u, v) with disparity d, in a W x H image.
    A value (the coefficients as they were when it was taken), so that later
    stages can hand it to compiled code.
    """

    coefficients: np.ndarray
    width: float
    height: float

    def __call__(self, rect_left: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        return self.at(rect_left[:, 0], rect_left[:, 1], np.asarray(disparity))

    def at(self, u: np.ndarray, v: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        """The offset at rectified left pixels (u, v) and disparities, broadcast."""
        c = self.coefficients  # the model of EpipolarMatcher._design, written out: it runs for every body and frame
        return c[0] + c[1] * (u / self.width - 0.5) + c[2] * (v / self.height - 0.5) + c[3] * (disparity / self.width)


@numba.njit(cache=True, nogil=True)
def _gated_costs(rect_left: np.ndarray, rect_right: np.ndarray, c: np.ndarray, width: float, height: float,
                 gate: float, min_disparity: float, max_disparity: float, radius_left: np.ndarray,
                 radius_right: np.ndarray, radius_weight: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """Every (left, right) pair's matching cost, ``NOT_A_PAIR`` outside the gates, and which are inside.

    A pair is inside when its rectified rows differ from the learned offset
    (:class:`LinearRowOffset`, the same arithmetic) by at most ``gate`` and its
    disparity is within the working range; its cost is that row error plus
    ``radius_weight`` times the radii's difference. Compiled: as numpy, a
    dozen broadcast calls on a few blobs cost more than the assignment itself.
    """
    n_left, n_right = rect_left.shape[0], rect_right.shape[0]
    cost = np.full((n_left, n_right), NOT_A_PAIR)
    gated = np.zeros((n_left, n_right), dtype=np.bool_)
    any_gated = False
    for i in range(n_left):
        u, v = rect_left[i, 0], rect_left[i, 1]
        for j in range(n_right):
            disparity = u - rect_right[j, 0]
            offset = c[0] + c[1] * (u / width - 0.5) + c[2] * (v / height - 0.5) + c[3] * (disparity / width)
            row_error = abs(v - rect_right[j, 1] - offset)
            if row_error <= gate and disparity >= min_disparity and disparity <= max_disparity:
                gated[i, j] = True
                any_gated = True
                cost[i, j] = row_error + radius_weight * abs(radius_left[i] - radius_right[j])
    return cost, gated, any_gated


def sampson_distance(F: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """(N_l, N_r) Sampson distances, in pixels, of every left/right pair under ``u_r^T F u_l = 0``.

    The first-order geometric distance of the pair from the epipolar
    constraint: ``(u_r^T F u_l)^2 / (|F u_l|_12^2 + |F^T u_r|_12^2)``, square-rooted.
    """
    ul = np.hstack([uv_left, np.ones((len(uv_left), 1))])
    ur = np.hstack([uv_right, np.ones((len(uv_right), 1))])
    Ful = ul @ F.T  # (N_l, 3): epipolar lines in the right image
    Ftur = ur @ F  # (N_r, 3): epipolar lines in the left image
    algebraic = ur @ Ful.T  # (N_r, N_l)
    denominator = (Ful[:, 0] ** 2 + Ful[:, 1] ** 2)[None, :] + (Ftur[:, 0] ** 2 + Ftur[:, 1] ** 2)[:, None]
    return (np.abs(algebraic) / np.sqrt(denominator)).T


class EpipolarMatcher:
    """Stereo correspondence from the rig's epipolar geometry, robust to imperfect rectification.

    In rectified coordinates a true pair has the same row, ``v_l = v_r``, and a
    positive disparity ``d = u_l - u_r > 0`` (the point is in front of both
    cameras). A real calibration leaves a residual row offset ``dy = v_l - v_r``
    that varies smoothly with position and, through small translation errors,
    with disparity (several pixels for the PS3 Eye recording's calibration).
    The matcher therefore learns it: accepted pairs' offsets are fitted by
    ``dy = a + b u + c v + e d`` (robustly, with a MAD-based scale; a constant
    while there are few samples). The gate starts at
    ``rectification_tolerance_px`` and closes to ``max(max_epipolar_px, 8 * scale)``
    (wide: unsynchronised cameras shift rows during fast motion, and the global
    assignment below, not the gate, is what keeps wrong pairs out)
    once the model is known.

    Candidates within the gate are assigned one-to-one by
    ``scipy.optimize.linear_sum_assignment`` on the cost ``|dy - model| + w |r_l - r_r|``.
    """

    MIN_SAMPLES = 30

    def __init__(self, rig: StereoRig, config: MatcherConfig | None = None) -> None:
        self.rig = rig
        self.config = config or MatcherConfig()
        # the last learning_window pairs' (u, v, disparity, dy), a ring: a refit reads them as one array (a
        # deque of tuples cost 0.6 ms to convert at 3000 samples, every 30 new ones)
        self._ring = np.empty((max(self.config.learning_window, 1), 4))
        self._written = 0
        self.coefficients = np.zeros(4)
        self.scale: float | None = None  # robust sigma of the residual row offset, px; None until learned
        self._new_samples = 0

    def _design(self, u: np.ndarray, v: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        width, height = self.rig.image_size
        u, v, disparity = np.broadcast_arrays(u, v, disparity)
        return np.stack([np.ones(u.shape), u / width - 0.5, v / height - 0.5, disparity / width], axis=-1)

    @property
    def row_offset(self) -> LinearRowOffset:
        """The row offset learned so far (zero until the first pairs are accepted)."""
        width, height = self.rig.image_size
        return LinearRowOffset(self.coefficients, float(width), float(height))

    @cached_property
    def min_disparity(self) -> float:
        rect = self.rig.rectification
        return rect.fx * rect.baseline / self.config.max_depth

    @cached_property
    def max_disparity(self) -> float:
        rect = self.rig.rectification
        return rect.fx * rect.baseline / self.config.min_depth

    @property
    def gate(self) -> float:
        if self.scale is None:
            return self.config.rectification_tolerance_px
        return max(self.config.max_epipolar_px, 8.0 * self.scale)

    def match(self, blobs_left: Blobs, blobs_right: Blobs) -> StereoMatches:
        config = self.config
        n_left, n_right = len(blobs_left), len(blobs_right)
        if n_left == 0 or n_right == 0:
            return _empty(n_left, n_right)
        rect_left = self.rig.rectify_points(blobs_left.uv, "left")
        rect_right = self.rig.rectify_points(blobs_right.uv, "right")
        width, height = self.rig.image_size
        cost, gated, any_gated = _gated_costs(rect_left, rect_right, self.coefficients, float(width), float(height),
                                              self.gate, self.min_disparity, self.max_disparity,
                                              blobs_left.radius, blobs_right.radius, config.radius_weight)
        if not any_gated:
            return _empty(n_left, n_right)
        rows, cols = linear_sum_assignment(cost)
        keep = gated[rows, cols]
        rows, cols = rows[keep], cols[keep]
        u, v = rect_left[rows, 0], rect_left[rows, 1]
        disparity, row_difference = u - rect_right[cols, 0], v - rect_right[cols, 1]
        if config.learn_rectification and len(rows):
            self._learn(np.column_stack([u, v, disparity, row_difference]))
            if min(self._written, len(self._ring)) < self.MIN_SAMPLES or self._new_samples >= 30:
                self._refit()
        offset = self.row_offset.at(u, v, disparity)  # with what this frame taught, as the pairs' triangulation
        return _matches(blobs_left, blobs_right, rows, cols, np.abs(row_difference - offset), offsets=offset)

    def _learn(self, samples: np.ndarray) -> None:
        """Keep (K, 4) new samples, the oldest dropped past ``learning_window``."""
        size, arrived = len(self._ring), len(samples)
        kept = samples[-size:]
        self._ring[(self._written + arrived - len(kept) + np.arange(len(kept))) % size] = kept
        self._written += arrived
        self._new_samples += arrived

    def _samples(self) -> np.ndarray:
        """The kept samples, oldest first."""
        size = len(self._ring)
        if self._written <= size:
            return self._ring[:self._written]
        start = self._written % size
        return np.concatenate([self._ring[start:], self._ring[:start]])

    def _refit(self) -> None:
        """Robust fit of the row offsets: least squares, then again without the > 3-sigma ones.

        With few samples only the constant term is estimated (their median), and
        the gate stays open.
        """
        self._new_samples = 0
        samples = self._samples()
        dy = samples[:, 3]
        if len(samples) < self.MIN_SAMPLES:
            self.coefficients = np.array([_median(dy), 0.0, 0.0, 0.0])
            return
        A = self._design(samples[:, 0], samples[:, 1], samples[:, 2])
        inliers = np.ones(len(dy), dtype=bool)
        coefficients, scale = self.coefficients, self.gate
        # a weak ridge on the slopes: samples from a few frames span little of the image or depth range
        ridge = np.diag([0.0, 1.0, 1.0, 1.0]) * self.MIN_SAMPLES
        for _ in range(3):
            Ai = A[inliers]
            coefficients = np.linalg.solve(Ai.T @ Ai + ridge, Ai.T @ dy[inliers])
            residual = dy - A @ coefficients
            scale = max(1.4826 * _median(np.abs(residual[inliers])), 0.05)
            inliers = np.abs(residual) <= 3.0 * scale
            if inliers.sum() < self.MIN_SAMPLES // 2:
                return
        if abs(coefficients[0]) > self.config.rectification_tolerance_px:
            return
        self.coefficients, self.scale = coefficients, scale


def _median(values: np.ndarray) -> float:
    """``np.median`` of a 1-d array, to the bit: the middle of the sorted values, or the mean of the two middle
    ones. Until the matcher has its first 30 samples it refits every frame it matches, and ``np.median``'s
    layers of checks cost ~10x a sort of a few dozen values."""
    ordered = np.sort(values)
    middle = len(ordered) // 2
    if len(ordered) % 2:
        return float(ordered[middle])
    return float((ordered[middle - 1] + ordered[middle]) / 2)


def match_epipolar(rig: StereoRig, blobs_left: Blobs, blobs_right: Blobs,
                   config: MatcherConfig | None = None) -> StereoMatches:
    """One frame, no history: epipolar matching with the rig's rectification taken as it is."""
    config = dataclasses.replace(config or MatcherConfig(), learn_rectification=False)
    matcher = EpipolarMatcher(rig, config)
    matcher.scale = config.max_epipolar_px / 4.0
    return matcher.match(blobs_left, blobs_right)


def relative_geometry(uv: np.ndarray) -> list[np.ndarray]:
    """Algorithm 1's descriptor of each feature: its offsets to every other feature, sorted by length."""
    out = []
    for i in range(len(uv)):
        offsets = np.delete(uv - uv[i], i, axis=0)
        order = np.lexsort((np.arctan2(offsets[:, 1], offsets[:, 0]), np.linalg.norm(offsets, axis=1)))
        out.append(offsets[order])
    return out


def match_paper(blobs_left: Blobs, blobs_right: Blobs, config: MatcherConfig | None = None) -> StereoMatches:
    """The paper's Algorithm 1: geometric correspondence from relative offsets, no calibration.

    Every (i, j) pair gets the error ``sum_k ||geom_i[k] - geom_j[k]||`` over
    the shorter of the two sorted offset lists; pairs are taken greedily by
    increasing error while neither feature is used, until ``shortest`` pairs
    exist. The algorithm returns *ambiguous correspondence* when it cannot get
    there: here, when the pairs left within ``max_geometry_error_px`` run out,
    or when two competing pairs for a free feature have the same error (no
    ordering decides between them).
    """
    config = config or MatcherConfig()
    n_left, n_right = len(blobs_left), len(blobs_right)
    shortest = min(n_left, n_right)
    if shortest == 0:
        return _empty(n_left, n_right, ambiguous=n_left != n_right)
    geometry_left, geometry_right = relative_geometry(blobs_left.uv), relative_geometry(blobs_right.uv)
    assignments = []
    for i, gi in enumerate(geometry_left):
        for j, gj in enumerate(geometry_right):
            k = min(len(gi), len(gj))
            error = float(np.sum(np.linalg.norm(gi[:k] - gj[:k], axis=1))) if k else 0.0
            assignments.append((error, i, j))
    assignments.sort()
    used_left, used_right = set(), set()
    pairs: list[tuple[int, int]] = []
    costs: list[float] = []
    for position, (error, i, j) in enumerate(assignments):
        if i in used_left or j in used_right:
            continue
        if error > config.max_geometry_error_px:
            break
        rival = next((e for e, a, b in assignments[position + 1 :]
                      if (a == i) != (b == j) and a not in used_left and b not in used_right), None)
        if rival is not None and rival - error <= config.tie_tolerance_px:
            return _matches(blobs_left, blobs_right, *_index_arrays(pairs), costs, ambiguous=True)
        used_left.add(i)
        used_right.add(j)
        pairs.append((i, j))
        costs.append(error)
        if len(pairs) == shortest:
            return _matches(blobs_left, blobs_right, *_index_arrays(pairs), costs)
    return _matches(blobs_left, blobs_right, *_index_arrays(pairs), costs, ambiguous=True)


class StereoMatcher:
    """The configured correspondence method, keeping whatever it learns between frames."""

    def __init__(self, rig: StereoRig, config: MatcherConfig | None = None) -> None:
        self.config = config or MatcherConfig()
        self.epipolar = EpipolarMatcher(rig, self.config)

    def match(self, blobs_left: Blobs, blobs_right: Blobs) -> StereoMatches:
        if self.config.method == "paper":
            return match_paper(blobs_left, blobs_right, self.config)
        return self.epipolar.match(blobs_left, blobs_right)
