"""Stereo pairs → 3-D points, by Hartley & Sturm's iterative linear least squares.

For a point X (homogeneous) seen at normalised coordinates (x, y) by a camera
with projection rows p1, p2, p3, each view gives two linear equations
``x p3·X - p1·X = 0`` and ``y p3·X - p2·X = 0``. Plain DLT minimises these
algebraic residuals, which are the image residuals scaled by the unknown depth
``w = p3·X``. Iterative-LS (Hartley & Sturm 1997, "Iterative-LS", as the paper
uses) re-weights each view's rows by ``1 / w`` from the previous solution and
solves again, converging to (nearly) the reprojection-error minimiser. It is
written here, compiled, point by point, because OpenCV's
``triangulatePoints`` is the unweighted DLT.

Points whose reprojection error exceeds a gate are outliers (a wrong stereo
pair cannot satisfy the epipolar constraint) and are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from mmtrack import camera_kernels
from mmtrack.match import StereoMatches
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig

MAX_ITERATIONS = 10  # Hartley & Sturm found convergence well within 10 steps


def iterative_ls(
    P_left: np.ndarray, P_right: np.ndarray, xy_left: np.ndarray, xy_right: np.ndarray
) -> np.ndarray:
    """Triangulate (N, 2) image points under (3, 4) projections: (N, 3) points.

    The projections map the points' frame to the coordinates in ``xy_*``
    (normalised coordinates with ``[I|0]``/``[R|T]`` give the best conditioning).
    """
    xy_left = np.ascontiguousarray(np.asarray(xy_left, dtype=np.float64).reshape(-1, 2))
    xy_right = np.ascontiguousarray(np.asarray(xy_right, dtype=np.float64).reshape(-1, 2))
    if len(xy_left) == 0:
        # no call into the kernel: frames with pairs reach it compiled inside :func:`triangulate_matches`' own,
        # and this entry of it is loaded when first called, ~20 ms at the first frame with every marker hidden
        return np.zeros((0, 3))
    return _iterative_ls(np.ascontiguousarray(P_left, dtype=np.float64),
                         np.ascontiguousarray(P_right, dtype=np.float64), xy_left, xy_right, MAX_ITERATIONS)


@numba.njit(cache=True, nogil=True)
def _iterative_ls(P_left: np.ndarray, P_right: np.ndarray, xy_left: np.ndarray, xy_right: np.ndarray,
                  iterations: int) -> np.ndarray:
    """Point by point: the four rows ``x p3 - p1``, ``y p3 - p2`` of both views, each view's rows weighted by
    ``1 / w`` of the last solution, the 3x3 normal equations of their first three columns against the fourth,
    until every depth settles to 1e-9. Compiled: numpy's einsum and batched solve, ten times over, cost
    ~140 us a frame for a handful of points."""
    n = xy_left.shape[0]
    points = np.zeros((n, 3))
    rows = np.empty((4, 4))
    for p in range(n):
        for c in range(4):
            rows[0, c] = xy_left[p, 0] * P_left[2, c] - P_left[0, c]
            rows[1, c] = xy_left[p, 1] * P_left[2, c] - P_left[1, c]
            rows[2, c] = xy_right[p, 0] * P_right[2, c] - P_right[0, c]
            rows[3, c] = xy_right[p, 1] * P_right[2, c] - P_right[1, c]
        weight_left, weight_right = 1.0, 1.0
        for _ in range(iterations):
            AtA = np.zeros((3, 3))
            Atb = np.zeros(3)
            for k in range(4):
                w = weight_left if k < 2 else weight_right
                w2 = w * w
                for i in range(3):
                    Atb[i] -= w2 * rows[k, i] * rows[k, 3]
                    for j in range(3):
                        AtA[i, j] += w2 * rows[k, i] * rows[k, j]
            point = np.linalg.solve(AtA, Atb)
            depth_left = point[0] * P_left[2, 0] + point[1] * P_left[2, 1] + point[2] * P_left[2, 2] + P_left[2, 3]
            depth_right = (point[0] * P_right[2, 0] + point[1] * P_right[2, 1] + point[2] * P_right[2, 2]
                           + P_right[2, 3])
            new_left = 1.0 / (1e-12 if abs(depth_left) < 1e-12 else depth_left)
            new_right = 1.0 / (1e-12 if abs(depth_right) < 1e-12 else depth_right)
            settled = max(abs(new_left / weight_left - 1.0), abs(new_right / weight_right - 1.0)) < 1e-9
            weight_left, weight_right = new_left, new_right
            points[p] = point
            if settled:
                break
    return points


def triangulate_pixels(rig: StereoRig, uv_left: np.ndarray, uv_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate distorted pixel pairs into left-frame points.

    Returns:
        points: (N, 3) metres in the left camera frame.
        reprojection_error: (N,) RMS over the two views of the distance, in
            pixels, between each detection and the point's reprojection.
    """
    uv_left = np.asarray(uv_left, dtype=np.float64).reshape(-1, 2)
    uv_right = np.asarray(uv_right, dtype=np.float64).reshape(-1, 2)
    xy_left = rig.left.normalize(uv_left)
    xy_right = rig.right.normalize(uv_right)
    P_left = np.hstack([np.eye(3), np.zeros((3, 1))])
    P_right = np.hstack([rig.R, rig.T.reshape(3, 1)])
    points = iterative_ls(P_left, P_right, xy_left, xy_right)
    if len(points) == 0:
        return points, np.zeros(0)
    proj_left, proj_right = rig.project(points)
    error = np.sqrt(0.5 * (np.sum((proj_left - uv_left) ** 2, axis=1) + np.sum((proj_right - uv_right) ** 2, axis=1)))
    return points, error


@fast_init
@dataclass(frozen=True)
class MarkerPoints:
    """Triangulated markers of one frame (the boundary type of this stage).

    Attributes:
        points: (N, 3) positions in the left camera frame, metres.
        reprojection_error: (N,) RMS reprojection error, pixels.
        uv_left, uv_right: (N, 2) the raw (distorted) detections they came from.
        left_index, right_index: (N,) indices of those detections in their frame.
        radius_px: (N,) mean detected blob radius of the two views, pixels.
        covariance: (N, 3, 3) first-order covariance of each point, m^2.
        row_offset: (N,) the rectified-row offset the matcher learned for each pair
            (``v_left - v_right`` of a perfect pair there), pixels.
    """

    points: np.ndarray
    reprojection_error: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    left_index: np.ndarray
    right_index: np.ndarray
    radius_px: np.ndarray
    covariance: np.ndarray | None = None
    row_offset: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


def point_covariance(rig: StereoRig, points: np.ndarray, sigma_left: np.ndarray, sigma_right: np.ndarray) -> np.ndarray:
    """(N, 3, 3) covariance of triangulated points from the detections' pixel sigmas.

    In the rectified left frame ``Z = f b / d`` (``d = u_l - u_r``),
    ``X = (u_l - c_x) Z / f``, ``Y = (v - c_y) Z / f``; the Jacobian with respect
    to ``(u_l, u_r, v)`` propagates the sigmas (the row is measured by both
    views), and ``R1^T`` takes the result back to the left camera frame.
    Rectified and raw pixels are taken to have the same scale, which is a
    first-order statement anyway.
    """
    if len(points) == 0:  # no call into the kernel (as :func:`iterative_ls`)
        return np.zeros((0, 3, 3))
    rect = rig.rectification
    return _covariance_terms(np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3),
                             np.ascontiguousarray(sigma_left, dtype=np.float64),
                             np.ascontiguousarray(sigma_right, dtype=np.float64),
                             np.ascontiguousarray(rect.R1, dtype=np.float64), float(rect.fx), float(rect.baseline))


@numba.njit(cache=True, nogil=True)
def _covariance_terms(points: np.ndarray, sigma_left: np.ndarray, sigma_right: np.ndarray, R1: np.ndarray, f: float,
                      b: float) -> np.ndarray:
    """:func:`point_covariance`, point by point: ``J diag(s_l^2, s_r^2, s_v^2) J^T`` in the rectified frame,
    then ``R1^T (.) R1``. Compiled: as numpy's stacked 3x3 products it was a third of a frame's triangulation."""
    n = points.shape[0]
    out = np.empty((n, 3, 3))
    J = np.zeros((3, 3))
    JM = np.empty((3, 3))
    rect = np.empty((3, 3))
    for p in range(n):
        X = points[p, 0] * R1[0, 0] + points[p, 1] * R1[0, 1] + points[p, 2] * R1[0, 2]
        Y = points[p, 0] * R1[1, 0] + points[p, 1] * R1[1, 1] + points[p, 2] * R1[1, 2]
        Z = points[p, 0] * R1[2, 0] + points[p, 1] * R1[2, 1] + points[p, 2] * R1[2, 2]
        x, y = X / Z, Y / Z
        dZ = Z**2 / (f * b)
        J[2, 0], J[2, 1] = -dZ, dZ
        J[0, 0], J[0, 1] = Z / f - x * dZ, x * dZ
        J[1, 0], J[1, 1], J[1, 2] = -y * dZ, y * dZ, Z / f
        variances = (sigma_left[p] ** 2, sigma_right[p] ** 2,
                     1.0 / (1.0 / sigma_left[p] ** 2 + 1.0 / sigma_right[p] ** 2))
        for i in range(3):
            for j in range(3):
                JM[i, j] = J[i, j] * variances[j]
        for i in range(3):
            for j in range(3):
                rect[i, j] = JM[i, 0] * J[j, 0] + JM[i, 1] * J[j, 1] + JM[i, 2] * J[j, 2]
        for i in range(3):  # (R1^T rect) R1, as numpy associates it
            for j in range(3):
                JM[i, j] = R1[0, i] * rect[0, j] + R1[1, i] * rect[1, j] + R1[2, i] * rect[2, j]
        for i in range(3):
            for j in range(3):
                out[p, i, j] = JM[i, 0] * R1[0, j] + JM[i, 1] * R1[1, j] + JM[i, 2] * R1[2, j]
    return out


@numba.njit(cache=True, nogil=True)
def _triangulated(K_left, D_left, K_right, D_right, R, T, M_right, M_right_inverse, uv_left, uv_right, offset,
                  shift, sigma_left, sigma_right, R1, f, b, max_reprojection_px):
    """:func:`triangulate_matches`' numbers in one compiled call: the kept pairs' index, points, reprojection
    errors and covariances. The stage runs on every frame a body is searched for; as numpy calls on a handful
    of points it cost ~0.15 ms a frame."""
    if shift:
        uv_right = camera_kernels.shift_rectified_rows(K_right, D_right, M_right, M_right_inverse, uv_right, offset)
    n = uv_left.shape[0]
    xy_left = camera_kernels.normalize(K_left, D_left, uv_left)
    xy_right = camera_kernels.normalize(K_right, D_right, uv_right)
    P_left = np.zeros((3, 4))
    P_right = np.empty((3, 4))
    for i in range(3):
        P_left[i, i] = 1.0
        for j in range(3):
            P_right[i, j] = R[i, j]
        P_right[i, 3] = T[i]
    points = _iterative_ls(P_left, P_right, xy_left, xy_right, MAX_ITERATIONS)
    in_right = np.empty((n, 3))
    for p in range(n):
        for i in range(3):
            in_right[p, i] = points[p, 0] * R[i, 0] + points[p, 1] * R[i, 1] + points[p, 2] * R[i, 2] + T[i]
    projected_left = camera_kernels.project(K_left, D_left, points)
    projected_right = camera_kernels.project(K_right, D_right, in_right)
    kept = np.empty(n, np.int64)
    errors = np.empty(n)
    count = 0
    for p in range(n):
        left = (projected_left[p, 0] - uv_left[p, 0]) ** 2 + (projected_left[p, 1] - uv_left[p, 1]) ** 2
        right = (projected_right[p, 0] - uv_right[p, 0]) ** 2 + (projected_right[p, 1] - uv_right[p, 1]) ** 2
        error = np.sqrt(0.5 * (left + right))
        if error <= max_reprojection_px and points[p, 2] > 0 and in_right[p, 2] > 0:
            kept[count] = p
            errors[count] = error
            count += 1
    kept, errors = kept[:count], errors[:count]
    kept_points = np.empty((count, 3))
    kept_left, kept_right = np.empty(count), np.empty(count)
    for row in range(count):
        kept_points[row] = points[kept[row]]
        kept_left[row], kept_right[row] = sigma_left[kept[row]], sigma_right[kept[row]]
    return kept, kept_points, errors, _covariance_terms(kept_points, kept_left, kept_right, R1, f, b)


def remove_epipolar_offset(rig: StereoRig, uv_right: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Move right detections by the learned rectified-row offset, so the pair's rays meet."""
    return rig.shift_rectified_rows(uv_right, offset, "right")


def triangulate_matches(rig: StereoRig, matches: StereoMatches, max_reprojection_px: float = 2.0,
                        sigma_left: np.ndarray | None = None, sigma_right: np.ndarray | None = None) -> MarkerPoints:
    """Triangulate the matched pairs; drop those behind a camera or beyond the reprojection gate.

    Where the matcher learned a residual rectification offset, it is removed
    from the right detection first; the reported pixels stay the raw ones.
    """
    uv_right = matches.uv_right
    offset = matches.epipolar_offset
    shift = offset is not None and len(uv_right) > 0 and np.abs(offset).max() > 1e-3
    kernel_rig = rig.kernel_stereo
    if kernel_rig is not None and sigma_left is not None and sigma_right is not None and len(uv_right):
        rect = rig.rectification
        offset = offset if shift else np.zeros(len(uv_right))
        kept, points, error, covariance = _triangulated(
            *kernel_rig[:6], kernel_rig[7], kernel_rig[8], np.ascontiguousarray(matches.uv_left, dtype=np.float64),
            np.ascontiguousarray(uv_right, dtype=np.float64), np.ascontiguousarray(offset, dtype=np.float64),
            bool(shift), np.ascontiguousarray(sigma_left, dtype=np.float64),
            np.ascontiguousarray(sigma_right, dtype=np.float64), np.ascontiguousarray(rect.R1, dtype=np.float64),
            float(rect.fx), float(rect.baseline), float(max_reprojection_px))
        return MarkerPoints(points=points, reprojection_error=error, uv_left=matches.uv_left[kept],
                            uv_right=matches.uv_right[kept], left_index=matches.left_index[kept],
                            right_index=matches.right_index[kept], radius_px=matches.radius_px[kept],
                            covariance=covariance, row_offset=matches.epipolar_offset[kept]
                            if matches.epipolar_offset is not None else np.zeros(len(kept)))
    if shift and offset is not None:
        uv_right = remove_epipolar_offset(rig, uv_right, offset)
    points, error = triangulate_pixels(rig, matches.uv_left, uv_right)
    if len(points):
        depth_right = rig.to_right_frame(points)[:, 2]
        keep = (error <= max_reprojection_px) & (points[:, 2] > 0) & (depth_right > 0)
    else:
        keep = np.zeros(0, dtype=bool)
    covariance = None
    if sigma_left is not None and sigma_right is not None:
        covariance = point_covariance(rig, points[keep], sigma_left[keep], sigma_right[keep])
    return MarkerPoints(
        covariance=covariance,
        points=points[keep],
        reprojection_error=error[keep],
        uv_left=matches.uv_left[keep],
        uv_right=matches.uv_right[keep],
        left_index=matches.left_index[keep],
        right_index=matches.right_index[keep],
        radius_px=matches.radius_px[keep],
        row_offset=matches.epipolar_offset[keep] if matches.epipolar_offset is not None else np.zeros(int(keep.sum())),
    )
