"""Cameras and the calibrated stereo rig.

Conventions (``contracts.md``): metres; OpenCV pixels, pixel (0, 0)'s centre at
(0, 0); camera frame x right, y down, z forward; the **left camera is the
reference frame**. Extrinsics follow ``cv2.stereoCalibrate``::

    x_right = R @ x_left + T

so for a side-by-side pair ``T[0]`` is about ``-baseline``.

Only *points* are undistorted and rectified here: whole images are never
remapped on the hot path. Everything the later stages need (rectification,
projection matrices, fundamental matrix, baseline) is derived once from K, D,
R, T and cached. The rig's files (ours, OpenCV's FileStorage, a pair of ROS
``camera_info``) are read and written by :mod:`mmtrack.io.rig_files`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from mmtrack import camera_kernels

#: distortion vector lengths OpenCV's plumb-bob/rational/thin-prism models use
DISTORTION_LENGTHS = (4, 5, 8, 12)

# OpenCV's undistortion is a fixed-point iteration. On a strong wide-angle lens it has not converged near
# the image corners after hundreds of steps (0.8 px off after 200 at k1 = -0.29, 1280x800, f = 428), so a
# few of its steps only seed Newton's method on the forward model, which converges quadratically.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-15)
_NEWTON_STEPS = 8
_NEWTON_TOLERANCE_PX = 1e-9


def distort_normalized(K: np.ndarray, D: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels of normalised points through K and D, and (N, 2, 2) d(pixel)/d(xy).

    The plumb-bob model (4 or 5 terms, what nearly every rig uses) is written
    out so that it costs a few array operations for any N; longer models go
    through ``cv2.projectPoints`` and its Jacobian.
    """
    x, y = xy[:, 0], xy[:, 1]
    if len(D) > 5:
        uv, jac = cv2.projectPoints(np.column_stack([x, y, np.ones(len(x))]), np.zeros(3), np.zeros(3), K, D)
        return uv.reshape(-1, 2), jac[:, 3:5].reshape(-1, 2, 2)
    k1, k2, p1, p2, k3 = np.pad(np.asarray(D, dtype=np.float64), (0, 5 - len(D)))
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    slope = 2 * k1 + r2 * (4 * k2 + 6 * k3 * r2)  # d(radial)/dx = slope * x
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    J = np.empty((len(x), 2, 2))
    J[:, 0, 0] = radial + slope * x * x + 2 * p1 * y + 6 * p2 * x
    J[:, 0, 1] = J[:, 1, 0] = slope * x * y + 2 * p1 * x + 2 * p2 * y
    J[:, 1, 1] = radial + slope * y * y + 6 * p1 * y + 2 * p2 * x
    uv = np.column_stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]])
    J_pixels = np.einsum("ij,njk->nik", K[:2, :2], J)
    return uv, J_pixels


def _points2(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV distortion.

    Attributes:
        K: (3, 3) intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        D: (n,) distortion coefficients, n in 4, 5, 8, 12 (OpenCV order).
    """

    K: np.ndarray
    D: np.ndarray

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) points given in this camera's frame to (N, 2) distorted pixels."""
        points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if len(points_cam) == 0:
            return np.zeros((0, 2))
        if self.kernel_coefficients is not None:
            return camera_kernels.project(self.kernel_intrinsics, self.kernel_coefficients, points_cam)
        uv, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), self.K, self.D)
        return uv.reshape(-1, 2)

    @cached_property
    def kernel_coefficients(self) -> np.ndarray | None:
        """D padded for the compiled lens model (``mmtrack/camera_kernels.py``); None for models it lacks."""
        return camera_kernels.padded_coefficients(self.D)

    @cached_property
    def kernel_intrinsics(self) -> np.ndarray:
        """K for the kernels, without skew: OpenCV's projection and undistortion ignore K[0, 1] too."""
        K = np.array(self.K, dtype=np.float64)
        K[0, 1] = 0.0
        return K

    def normalize(self, uv: np.ndarray, initial: np.ndarray | None = None) -> np.ndarray:
        """Undistort (N, 2) pixels to (N, 2) normalised image coordinates (x/z, y/z).

        Converged to 1e-9 px of reprojection (Newton's method from OpenCV's
        estimate, or from ``initial``); a pixel outside the lens's one-to-one
        range keeps the best point found.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if initial is None and self.kernel_coefficients is not None:
            return camera_kernels.normalize(self.kernel_intrinsics, self.kernel_coefficients, uv)
        if initial is None:
            xy = cv2.undistortPoints(_points2(uv), self.K, self.D, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        else:
            xy = np.array(initial, dtype=np.float64).reshape(-1, 2)
        for _ in range(_NEWTON_STEPS):
            projected, J = distort_normalized(self.K, self.D, xy)
            residual = uv - projected
            if np.abs(residual).max() < _NEWTON_TOLERANCE_PX:
                break
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            safe = np.abs(det) > 1e-12
            det = np.where(safe, det, 1.0)
            step_x = (J[:, 1, 1] * residual[:, 0] - J[:, 0, 1] * residual[:, 1]) / det
            step_y = (J[:, 0, 0] * residual[:, 1] - J[:, 1, 0] * residual[:, 0]) / det
            xy = xy + np.where(safe[:, None], np.column_stack([step_x, step_y]), 0.0)
        return xy

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Undistort (N, 2) pixels to (N, 2) ideal pinhole pixels of the same K."""
        xy = self.normalize(uv)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    @property
    def focal(self) -> float:
        """Mean focal length in pixels."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))


@dataclass(frozen=True)
class Rectification:
    """Output of ``cv2.stereoRectify`` (zero disparity at infinity).

    ``R1``/``R2`` rotate the left/right camera frame into its rectified frame;
    ``P1``/``P2`` project rectified-frame points into rectified pixels, so a point
    has the same row in both and disparity ``d = u_l - u_r = fx * baseline / Z``.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray

    @property
    def fx(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline(self) -> float:
        """Baseline in metres from P2 (``P2[0, 3] = -fx * b``)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])


@dataclass(frozen=True, eq=False)
class StereoRig:
    """A calibrated stereo pair; the left camera is the reference frame.

    Attributes:
        image_size: (width, height) in pixels, the same for both cameras.
        left, right: the two cameras.
        R: (3, 3) rotation, ``x_right = R @ x_left + T``.
        T: (3,) translation in metres.
    """

    image_size: tuple[int, int]
    left: Camera
    right: Camera
    R: np.ndarray
    T: np.ndarray
    source: str = field(default="", compare=False)

    # --- derived geometry -------------------------------------------------
    @cached_property
    def kernel_rotation(self) -> np.ndarray:
        """R as contiguous float64, for the compiled kernels."""
        return np.ascontiguousarray(self.R, dtype=np.float64)

    @cached_property
    def kernel_translation(self) -> np.ndarray:
        return np.ascontiguousarray(self.T, dtype=np.float64).ravel()

    @cached_property
    def kernel_stereo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                     np.ndarray, np.ndarray] | None:
        """The rig for the compiled kernels: ``(K_left, D_left, K_right, D_right, R, T, M_left, M_right,
        M_right^-1)`` with ``M = P_rect[:, :3] R_rect``; None where a lens model is not theirs."""
        if self.left.kernel_coefficients is None or self.right.kernel_coefficients is None:
            return None
        return (self.left.kernel_intrinsics, self.left.kernel_coefficients, self.right.kernel_intrinsics,
                self.right.kernel_coefficients, self.kernel_rotation, self.kernel_translation,
                self._rectifying_map("left"), self._rectifying_map("right"), self._unrectifying_map("right"))

    @property
    def baseline(self) -> float:
        """Distance between the optical centres, metres."""
        return float(np.linalg.norm(self.T))

    @cached_property
    def projection_left(self) -> np.ndarray:
        """(3, 4) ``K_l [I | 0]``: left-frame points to undistorted left pixels."""
        return self.left.K @ np.hstack([np.eye(3), np.zeros((3, 1))])

    @cached_property
    def projection_right(self) -> np.ndarray:
        """(3, 4) ``K_r [R | T]``: left-frame points to undistorted right pixels."""
        return self.right.K @ np.hstack([self.R, self.T.reshape(3, 1)])

    @cached_property
    def essential(self) -> np.ndarray:
        """E = [T]x R, so that ``x_r^T E x_l = 0`` for normalised coordinates."""
        tx, ty, tz = self.T
        skew = np.array([[0.0, -tz, ty], [tz, 0.0, -tx], [-ty, tx, 0.0]])
        return skew @ self.R

    @cached_property
    def fundamental(self) -> np.ndarray:
        """F = K_r^-T E K_l^-1 on *undistorted* pixels: ``u_r^T F u_l = 0``."""
        F = np.linalg.inv(self.right.K).T @ self.essential @ np.linalg.inv(self.left.K)
        return F / np.linalg.norm(F)

    @cached_property
    def rectification(self) -> Rectification:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            self.left.K, self.left.D, self.right.K, self.right.D, tuple(self.image_size),
            self.R, self.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
        )
        return Rectification(R1=R1, R2=R2, P1=P1, P2=P2, Q=Q)

    # --- points -------------------------------------------------------------
    def camera(self, side: str) -> Camera:
        if side == "left":
            return self.left
        if side == "right":
            return self.right
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")

    def project(self, points_left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) left-frame points into both cameras: (N, 2) distorted pixels each."""
        points_left = np.asarray(points_left, dtype=np.float64).reshape(-1, 3)
        points_right = points_left @ self.R.T + self.T
        return self.left.project(points_left), self.right.project(points_right)

    def _rectifying(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, P) of one camera's rectification."""
        rect = self.rectification
        return (rect.R1, rect.P1) if side == "left" else (rect.R2, rect.P2)

    @cached_property
    def _rectifying_maps(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per side, ``M = P[:, :3] R`` (undistorted ray → rectified pixel) and its inverse."""
        maps = {}
        for side in ("left", "right"):
            R_rect, P_rect = self._rectifying(side)
            M = np.ascontiguousarray(P_rect[:, :3] @ R_rect)
            maps[side] = (M, np.ascontiguousarray(np.linalg.inv(M)))
        return maps

    def _rectifying_map(self, side: str) -> np.ndarray:
        return self._rectifying_maps[side][0]

    def _unrectifying_map(self, side: str) -> np.ndarray:
        return self._rectifying_maps[side][1]

    def rectify_points(self, uv: np.ndarray, side: str) -> np.ndarray:
        """Distorted pixels of one camera → (N, 2) rectified pixels (rows agree across cameras)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        camera = self.camera(side)
        if camera.kernel_coefficients is not None:
            return camera_kernels.rectify(camera.kernel_intrinsics, camera.kernel_coefficients,
                                          self._rectifying_map(side), uv)
        R_rect, P_rect = self._rectifying(side)
        rays = np.hstack([self.camera(side).normalize(uv), np.ones((len(uv), 1))]) @ (P_rect[:, :3] @ R_rect).T
        return rays[:, :2] / rays[:, 2:]

    def unrectify_points(self, uv_rect: np.ndarray, side: str) -> np.ndarray:
        """Rectified pixels of one camera → its raw (distorted) pixels; inverse of :meth:`rectify_points`."""
        uv_rect = np.asarray(uv_rect, dtype=np.float64).reshape(-1, 2)
        if len(uv_rect) == 0:
            return np.zeros((0, 2))
        camera = self.camera(side)
        if camera.kernel_coefficients is not None:
            return camera_kernels.unrectify(camera.kernel_intrinsics, camera.kernel_coefficients,
                                            self._unrectifying_map(side), uv_rect)
        R_rect, P_rect = self._rectifying(side)
        rays_rect = np.hstack([uv_rect, np.ones((len(uv_rect), 1))]) @ np.linalg.inv(P_rect[:, :3]).T
        return self.camera(side).project(rays_rect @ R_rect)  # R^T applied to each row

    def shift_rectified_rows(self, uv: np.ndarray, rows: np.ndarray, side: str) -> np.ndarray:
        """Raw pixels of one camera moved by ``rows`` (N,) along their rectified row (``v_rect + rows``), back
        as raw pixels: how the matcher's learned row offset is taken off a detection (or, negated, put on a
        prediction)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        rows = np.ascontiguousarray(rows, dtype=np.float64).reshape(-1)
        if len(uv) == 0:
            return np.zeros((0, 2))
        camera = self.camera(side)
        if camera.kernel_coefficients is not None:
            return camera_kernels.shift_rectified_rows(camera.kernel_intrinsics, camera.kernel_coefficients,
                                                       self._rectifying_map(side), self._unrectifying_map(side),
                                                       np.ascontiguousarray(uv), rows)
        rectified = self.rectify_points(uv, side)
        rectified[:, 1] += rows
        return self.unrectify_points(rectified, side)

    def to_right_frame(self, points_left: np.ndarray) -> np.ndarray:
        return np.asarray(points_left, dtype=np.float64).reshape(-1, 3) @ self.R.T + self.T
