"""Rigid-body geometry every stage shares: SO(3) and SE(3) in plain numpy arrays.

Conventions (``contracts.md``):

* ``T_a_b`` is a 4x4 homogeneous transform taking points in frame b to frame a:
  ``p_a = R p_b + t``;
* quaternions are ``(x, y, z, w)``, as scipy, ROS and the TUM format write
  them; where one of the two signs is chosen, ``w >= 0``;
* a rotation vector is axis times angle (radians), the log of SO(3).

Functions accept one item or a stack of them (leading axes), as evo's
``core/lie_algebra`` does, and compute with scipy or OpenCV, whichever is
fastest at that size (compiled where one item's call overhead would be the cost).
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors → (..., 3, 3) cross-product matrices: ``skew(a) @ b = a x b``."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape == (3,):  # one vector, on the smoother's per-frame path: a literal is ~5x faster than the general case
        return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations and (..., 3) translations → (..., 4, 4) transforms."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """``T^-1`` of (..., 4, 4) rigid transforms, from ``R^T`` and ``-R^T t`` (no general inversion)."""
    T = np.asarray(T, dtype=np.float64)
    R_inverse = np.swapaxes(T[..., :3, :3], -1, -2)
    return se3(R_inverse, -np.einsum("...ij,...j->...i", R_inverse, T[..., :3, 3]))


def so3_exp(rotation_vector: npt.ArrayLike) -> np.ndarray:
    """(..., 3) rotation vectors → (..., 3, 3) rotation matrices."""
    v = np.asarray(rotation_vector, dtype=np.float64)
    if v.shape == (3,):
        return cv2.Rodrigues(v.reshape(3, 1))[0]  # one matrix: OpenCV's is ~10x faster than scipy's
    return Rotation.from_rotvec(v.reshape(-1, 3)).as_matrix().reshape(*v.shape[:-1], 3, 3)


def so3_log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 3) rotation vectors."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3):
        return cv2.Rodrigues(R)[0].ravel()
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*R.shape[:-2], 3)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle (radians) of the rotation between ``R_a`` and ``R_b``: ``|log(R_a R_b^T)|``.

    As ``cv2.Rodrigues`` (:func:`so3_log`) gives it: ``acos((tr M - 1) / 2)`` for ``M = R_a R_b^T``, and
    exactly 0 where M's skew part is below 1e-5 with ``tr M > 1`` (OpenCV's small-angle branch, which the
    callers' thresholds were set against). Compiled, without OpenCV's re-orthonormalisation of M (an SVD
    that moves the angle by ~1e-16 / sin(angle)): the call cost ~12 us, twice in each pose hypothesis.
    """
    return float(_rotation_angle(np.ascontiguousarray(R_a, dtype=np.float64),
                                 np.ascontiguousarray(R_b, dtype=np.float64)))


@numba.njit(cache=True, nogil=True)
def _rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = R_a[i, 0] * R_b[j, 0] + R_a[i, 1] * R_b[j, 1] + R_a[i, 2] * R_b[j, 2]
    rx, ry, rz = M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]
    s = np.sqrt((rx * rx + ry * ry + rz * rz) * 0.25)
    c = (M[0, 0] + M[1, 1] + M[2, 2] - 1) * 0.5
    c = 1.0 if c > 1.0 else (-1.0 if c < -1.0 else c)
    if s < 1e-5 and c > 0:
        return 0.0
    return np.arccos(c)


def rotation_angles(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """:func:`rotation_angle` of (..., 3, 3) stacks, item by item."""
    between = np.asarray(R_a, dtype=np.float64) @ np.swapaxes(np.asarray(R_b, dtype=np.float64), -1, -2)
    return np.linalg.norm(so3_log(between), axis=-1)


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of one rotation matrix, qw >= 0 (:func:`quaternion_of_matrix`)."""
    return quaternion_of_matrix(np.ascontiguousarray(R, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def quaternion_of_matrix(R: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of a 3x3 rotation matrix, qw >= 0: Eigen's conversion (GTSAM's ``Rot3.toQuaternion``),
    the same bits on every rotation tried (200k, near 0 and pi among them).

    With the trace ``tr = R00 + (R11 + R22)`` (summed in Eigen's order) positive, ``qw = sqrt(tr + 1) / 2`` and
    the vector part from the skew part of R over ``4 qw``; otherwise from the largest diagonal element i,
    ``q_i = sqrt(R_ii - R_jj - R_kk + 1) / 2``, the rest from the symmetric and skew parts over ``4 q_i``.
    Compiled: through GTSAM a conversion is a Rot3 built from numpy and five calls, most of what an estimate's
    read-back costs.
    """
    q = np.empty(4)
    trace = R[0, 0] + (R[1, 1] + R[2, 2])
    if trace > 0.0:
        s = np.sqrt(trace + 1.0)
        q[3] = 0.5 * s
        s = 0.5 / s
        q[0] = (R[2, 1] - R[1, 2]) * s
        q[1] = (R[0, 2] - R[2, 0]) * s
        q[2] = (R[1, 0] - R[0, 1]) * s
    else:
        i = 0
        if R[1, 1] > R[0, 0]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j = (i + 1) % 3
        k = (j + 1) % 3
        s = np.sqrt(R[i, i] - R[j, j] - R[k, k] + 1.0)
        q[i] = 0.5 * s
        s = 0.5 / s
        q[3] = (R[k, j] - R[j, k]) * s
        q[j] = (R[j, i] + R[i, j]) * s
        q[k] = (R[k, i] + R[i, k]) * s
    if q[3] < 0.0:
        for a in range(4):
            q[a] = -q[a]
    return q


def quaternions_xyzw(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices → (N, 4) quaternions ``(x, y, z, w)`` (scipy's sign, which is not fixed)."""
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()


def rotations_from_xyzw(quaternions: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions ``(x, y, z, w)``, normalised first → (..., 3, 3) rotation matrices."""
    q = np.asarray(quaternions, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*q.shape[:-1], 3, 3)


def transforms_from_xyzw(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """(N, 3) positions and (N, 4) quaternions → (N, 4, 4) transforms."""
    return se3(rotations_from_xyzw(quaternions), positions)
