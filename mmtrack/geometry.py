"""Rigid-body geometry every stage shares: SO(3) and SE(3) in plain numpy arrays.

Conventions (``contracts.md``):

* ``T_a_b`` is a 4x4 homogeneous transform taking points in frame b to frame a:
  ``p_a = R p_b + t``;
* quaternions are ``(x, y, z, w)``, as scipy, ROS and the TUM format write
  them; where one of the two signs is chosen, ``w >= 0``;
* a rotation vector is axis times angle (radians), the log of SO(3).

Functions accept one item or a stack of them (leading axes), as evo's
``core/lie_algebra`` does, and compute with scipy, OpenCV or GTSAM, whichever
is fastest at that size.
"""

from __future__ import annotations

from typing import Any

import cv2
import gtsam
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
    """The angle (radians) of the rotation between ``R_a`` and ``R_b``: ``|log(R_a R_b^T)|``."""
    return float(np.linalg.norm(so3_log(np.asarray(R_a, dtype=np.float64) @ np.asarray(R_b, dtype=np.float64).T)))


def rotation_angles(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """:func:`rotation_angle` of (..., 3, 3) stacks, item by item."""
    between = np.asarray(R_a, dtype=np.float64) @ np.swapaxes(np.asarray(R_b, dtype=np.float64), -1, -2)
    return np.linalg.norm(so3_log(between), axis=-1)


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of one rotation matrix, qw >= 0 (GTSAM's conversion: ~50x faster than scipy's for one)."""
    q: Any = gtsam.Rot3(np.asarray(R, dtype=np.float64)).toQuaternion()  # GTSAM's stubs leave its type unknown
    xyzw = np.array([q.x(), q.y(), q.z(), q.w()])
    return -xyzw if xyzw[3] < 0 else xyzw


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
