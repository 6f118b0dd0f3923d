"""Identified markers → a body's pose and its covariance, from one stereo frame.

1. **Arun / Kabsch**: the rotation and translation that best align the body's
   model markers with their triangulated positions (least squares, as the
   paper).
2. **Gauss–Newton** on the stereo reprojection error of the assigned markers,
   each detection weighted by its own centroid sigma. Triangulated points have
   depth errors ~10x their lateral errors, which Kabsch weights equally; the
   image-space cost weights every direction correctly. The state is perturbed
   on the left, in the left camera frame::

       t <- t + dt,   R <- exp([dtheta]x) R

   so ``(J^T W J)^-1`` is directly the contract's covariance, order
   ``(x, y, z, rot_x, rot_y, rot_z)``.
3. **Mirror check**: a flat target seen from afar has a second, mirrored
   minimum (its normal reflected about the line of sight). For planar bodies
   Gauss–Newton is also started there; both minima are returned to whoever
   must decide between them (identification calls a close pair ambiguous).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from mmtrack import camera_kernels
from mmtrack.geometry import rotation_angle, skew, so3_exp
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig

MAX_ITERATIONS = 15
PLANAR_RATIO = 0.05  # smallest/largest singular value of the centred model below this: planar


def kabsch(model: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising ``sum |measured - (R model + t)|^2`` (Arun et al. 1987).

    With centred point sets and ``H = sum m_i p_i^T = U S V^T``, ``R = V diag(1, 1, d) U^T``,
    ``d = sign(det(V U^T))`` (no reflections). Written out and compiled rather than through
    scipy's ``Rotation.align_vectors``, whose input checks cost ~10x the SVD on
    this per-frame path (and numpy's dozen small calls ~70 us, ten times the compiled one).
    """
    return _kabsch(np.ascontiguousarray(model, dtype=np.float64), np.ascontiguousarray(measured, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def _kabsch(model: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    model_centre, measured_centre = _column_means(model), _column_means(measured)
    H = np.zeros((3, 3))
    for i in range(model.shape[0]):
        a, b = model[i] - model_centre, measured[i] - measured_centre
        for r in range(3):
            for c in range(3):
                H[r, c] += a[r] * b[c]
    U, _, Vt = np.linalg.svd(H)
    V = np.ascontiguousarray(Vt.T)
    d = 1.0 if np.linalg.det(V @ U.T) >= 0.0 else -1.0
    for r in range(3):
        V[r, 2] *= d
    R = V @ np.ascontiguousarray(U.T)
    return R, measured_centre - R @ model_centre


def _project_with_jacobian(K: np.ndarray, D: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of camera-frame points and d(uv)/d(point), (N, 2) and (N, 2, 3).

    With rvec = tvec = 0, OpenCV's Jacobian with respect to tvec *is* the
    Jacobian with respect to the point.
    """
    uv, jac = cv2.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    return uv.reshape(-1, 2), jac[:, 3:6].reshape(-1, 2, 3)


@fast_init
@dataclass(frozen=True)
class StereoObservations:
    """The detections of a body's markers in one frame.

    Attributes:
        model: (K, 3) the markers' body-frame positions.
        uv_left, uv_right: (K, 2) raw pixels; NaN where that camera did not see it.
        sigma_left, sigma_right: (K,) centroid sigmas, pixels.
    """

    model: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    sigma_left: np.ndarray
    sigma_right: np.ndarray


@fast_init
@dataclass(frozen=True)
class PoseFit:
    """A pose fitted to one frame's detections.

    Attributes:
        R, t: ``p_left = R p_body + t``.
        covariance: (6, 6), order (x, y, z, rot_x, rot_y, rot_z), left frame, left perturbation.
        chi2: sum of squared sigma-normalised reprojection residuals.
        dof: residuals minus 6.
        reprojection_rms: RMS residual, pixels.
    """

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray
    chi2: float
    dof: int
    reprojection_rms: float


_EYE3 = np.eye(3)
_ZERO3 = np.zeros(3)


def project_body(rig: StereoRig, model: np.ndarray, R: np.ndarray, t: np.ndarray,
                 sides: tuple[str, ...] = ("left", "right")) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Pixels of body-frame points at (R, t) in each camera and their Jacobians (N, 2, 6).

    The Jacobian is with respect to the contract's perturbation ``(dt, dtheta)``:
    ``d p / d(dt) = I`` and ``d p / d(dtheta) = -[R m]x`` for ``p = R m + t``.
    """
    rotated = np.ascontiguousarray(model @ R.T)
    out = {}
    if all(rig.camera(side).kernel_coefficients is not None for side in sides):
        t = np.asarray(t, dtype=np.float64)
        for side in sides:
            camera = rig.camera(side)
            R_camera, T_camera = (_EYE3, _ZERO3) if side == "left" else (rig.kernel_rotation, rig.kernel_translation)
            out[side] = camera_kernels.project_pose(camera.kernel_intrinsics, camera.kernel_coefficients, R_camera,
                                                    T_camera, rotated, t)
        return out
    points_left = rotated + t
    d_point = np.empty((len(rotated), 3, 6))
    d_point[:, :, :3] = _EYE3
    d_point[:, :, 3:] = -skew(rotated)
    for side in sides:
        if side == "left":
            projected, d_uv = _project_with_jacobian(rig.left.K, rig.left.D, points_left)
            d_camera = d_point
        else:
            projected, d_uv = _project_with_jacobian(rig.right.K, rig.right.D, points_left @ rig.R.T + rig.T)
            d_camera = np.einsum("ij,njk->nik", rig.R, d_point)
        out[side] = (projected, np.einsum("nij,njk->nik", d_uv, d_camera))
    return out


def residuals_and_jacobian(rig: StereoRig, obs: StereoObservations, R: np.ndarray,
                           t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sigma-whitened reprojection residuals (measured - predicted) and their Jacobian (N, 6).

    The Jacobian is with respect to the left perturbation ``(dt, dtheta)``.
    """
    if rig.left.kernel_coefficients is not None and rig.right.kernel_coefficients is not None:
        return camera_kernels.stereo_residuals(
            rig.left.kernel_intrinsics, rig.left.kernel_coefficients, rig.right.kernel_intrinsics,
            rig.right.kernel_coefficients, rig.kernel_rotation, rig.kernel_translation,
            np.ascontiguousarray(obs.model, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
            np.asarray(t, dtype=np.float64), obs.uv_left, obs.uv_right, obs.sigma_left, obs.sigma_right)
    residuals, jacobians = [], []
    for side, uv, sigma in (("left", obs.uv_left, obs.sigma_left), ("right", obs.uv_right, obs.sigma_right)):
        seen = np.isfinite(uv[:, 0])
        if not seen.any():
            continue
        projected, J = project_body(rig, obs.model[seen], R, t, (side,))[side]
        weight = 1.0 / sigma[seen]
        residuals.append(((uv[seen] - projected) * weight[:, None]).ravel())
        jacobians.append((J * weight[:, None, None]).reshape(-1, 6))
    return np.concatenate(residuals), np.concatenate(jacobians)


def gauss_newton(rig: StereoRig, obs: StereoObservations, R: np.ndarray, t: np.ndarray,
                 iterations: int = MAX_ITERATIONS, cauchy_width: float = 0.0) -> PoseFit:
    """Minimise the weighted stereo reprojection error from (R, t).

    ``cauchy_width > 0``: iteratively reweighted by Cauchy's kernel per
    detection (compiled path only; the covariance is then the unweighted one).
    """
    if rig.left.kernel_coefficients is not None and rig.right.kernel_coefficients is not None:
        R, t, covariance, chi2, rows, rms = camera_kernels.gauss_newton(
            rig.left.kernel_intrinsics, rig.left.kernel_coefficients, rig.right.kernel_intrinsics,
            rig.right.kernel_coefficients, rig.kernel_rotation, rig.kernel_translation,
            np.ascontiguousarray(obs.model, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
            np.array(t, dtype=np.float64), obs.uv_left, obs.uv_right, obs.sigma_left, obs.sigma_right, iterations,
            float(cauchy_width))
        return PoseFit(R, t, covariance, float(chi2), int(rows) - 6, float(rms))
    R, t = R.copy(), t.copy()
    r, J = residuals_and_jacobian(rig, obs, R, t)
    cost = float(r @ r)
    for _ in range(iterations):
        H = J.T @ J
        try:
            step = np.linalg.solve(H, J.T @ r)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(H, J.T @ r, rcond=None)[0]
        t = t + step[:3]
        R = so3_exp(step[3:]) @ R
        r, J = residuals_and_jacobian(rig, obs, R, t)
        previous, cost = cost, float(r @ r)
        # Gauss-Newton converges linearly on these small-residual problems (~30x per step): stop once
        # a step moves the markers by a micrometre, or no longer changes chi2 by a thousandth
        if np.abs(step).max() < 1e-6 or abs(previous - cost) < 1e-3:
            break
    return _fit(obs, R, t, r, J)


def fitted_start(rig: StereoRig, obs: StereoObservations, R: np.ndarray, t: np.ndarray, iterations: int,
                 cauchy_width: float) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`gauss_newton`'s pose from (R, t), and the largest whitened residual there: (R, t, residual)."""
    if rig.left.kernel_coefficients is not None and rig.right.kernel_coefficients is not None:
        R, t, residual = camera_kernels.fitted_start(
            rig.left.kernel_intrinsics, rig.left.kernel_coefficients, rig.right.kernel_intrinsics,
            rig.right.kernel_coefficients, rig.kernel_rotation, rig.kernel_translation,
            np.ascontiguousarray(obs.model, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
            np.array(t, dtype=np.float64), obs.uv_left, obs.uv_right, obs.sigma_left, obs.sigma_right, iterations,
            float(cauchy_width))
        return R, t, float(residual)
    fit = gauss_newton(rig, obs, R, t, iterations, cauchy_width)
    residuals, _ = residuals_and_jacobian(rig, obs, fit.R, fit.t)
    return fit.R, fit.t, float(np.abs(residuals).max())


def _fit(obs: StereoObservations, R: np.ndarray, t: np.ndarray, r: np.ndarray, J: np.ndarray) -> PoseFit:
    """The fit at (R, t) from its whitened residuals and Jacobian: covariance ``(J^T J)^-1``, chi2, pixel RMS."""
    H = J.T @ J
    covariance = np.linalg.pinv(H)
    # residuals are sigma-normalised; report the pixel RMS with the sigmas put back
    sigmas = np.concatenate([np.repeat(s[np.isfinite(u[:, 0])], 2) for s, u in
                             ((obs.sigma_left, obs.uv_left), (obs.sigma_right, obs.uv_right))])
    return PoseFit(R, t, 0.5 * (covariance + covariance.T), float(r @ r), len(r) - 6,
                   float(np.sqrt(np.mean((r * sigmas) ** 2))))


def is_planar(model: np.ndarray) -> bool:
    """Whether the markers lie in a plane: three do, more when the centred set's smallest singular value is
    under ``PLANAR_RATIO`` of its largest."""
    return bool(_is_planar(np.ascontiguousarray(model, dtype=np.float64), PLANAR_RATIO))


@numba.njit(cache=True, nogil=True)
def _is_planar(model: np.ndarray, ratio: float) -> bool:
    if model.shape[0] == 3:
        return True
    centred = model - _column_means(model)
    singular = np.linalg.svd(centred)[1]
    return singular[-1] < ratio * singular[0]


@numba.njit(cache=True, nogil=True)
def _column_means(points: np.ndarray) -> np.ndarray:
    centre = np.zeros(points.shape[1])
    for i in range(points.shape[0]):
        centre += points[i]
    return centre / points.shape[0]


def mirrored_start(model: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The planar target's mirror pose: its normal reflected about the line of sight to it.

    The rotation taking the normal n to its mirror m = 2 (n.s) s - n (s the unit
    line of sight to the centre) is about ``n x m`` by ``atan2(|n x m|, n.m)``;
    it turns the body about its centre. Compiled: numpy's two dozen small calls
    cost ~110 us a hypothesis.
    """
    return _mirrored_start(np.ascontiguousarray(model, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
                           np.ascontiguousarray(t, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def _mirrored_start(model: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    model_centre = _column_means(model)
    normal_body = np.ascontiguousarray(np.linalg.svd(model - model_centre)[2][-1])
    centre = R @ model_centre + t
    sight = centre / np.sqrt(centre @ centre)
    normal = R @ normal_body
    mirrored = 2.0 * (normal @ sight) * sight - normal
    axis = np.array([normal[1] * mirrored[2] - normal[2] * mirrored[1],
                     normal[2] * mirrored[0] - normal[0] * mirrored[2],
                     normal[0] * mirrored[1] - normal[1] * mirrored[0]])
    sine = np.sqrt(axis @ axis)
    if sine < 1e-9:
        return R.copy(), t.copy()  # seen exactly head-on: the two minima coincide
    turn = axis * (np.arctan2(sine, normal @ mirrored) / sine)
    flip = camera_kernels.rodrigues(turn[0], turn[1], turn[2])
    R_m = flip @ R
    return R_m, centre - R_m @ model_centre


def fit_pose_candidates(rig: StereoRig, obs: StereoObservations, R0: np.ndarray, t0: np.ndarray) -> list[PoseFit]:
    """Gauss–Newton from (R0, t0), and for a flat body from its mirror too: every distinct minimum, best first.

    A flat target far away has two poses that fit its images nearly alike (its
    normal reflected about the line of sight). Which one Kabsch's start falls
    into says nothing, so both are fitted and their chi-squares compared; when
    they are close the caller must call the frame ambiguous, not pick one.
    """
    fit = gauss_newton(rig, obs, R0, t0)
    if not is_planar(obs.model):
        return [fit]
    R_m, t_m = mirrored_start(obs.model, fit.R, fit.t)
    if rotation_angle(R_m, fit.R) < 1e-6:
        return [fit]  # seen exactly head-on: the two minima coincide
    mirror = gauss_newton(rig, obs, R_m, t_m)
    if rotation_angle(mirror.R, fit.R) < 1e-3:
        return [fit]  # the mirror start fell back into the same minimum
    return sorted([fit, mirror], key=lambda f: f.chi2)


def fit_pose(rig: StereoRig, obs: StereoObservations, R0: np.ndarray, t0: np.ndarray) -> PoseFit:
    """The best of :func:`fit_pose_candidates`."""
    return fit_pose_candidates(rig, obs, R0, t0)[0]
