"""Ground truth against estimates: interpolation in time, clock offsets, frame alignment.

* **Interpolation.** The 120 Hz ground truth is evaluated at each estimate's
  time: positions linearly, rotations by SLERP (``scipy``'s ``Slerp``), never
  across a gap in the truth longer than ``max_gap`` (Motive leaves occluded
  samples empty) — not nearest-stamp.
* **Clock offset.** With ``truth_time = estimate_time + offset``, the offset
  minimising the position RMSE of a moving trajectory (bounded scalar search).
* **Frame alignment.** The mocap tracks a marker tree on the camera assembly
  (frame M) and one on the target (P), in its world W; the tracker reports
  ``T_L_B``. Per sample ``T_L_B = X (T_W_M^-1 T_W_P) Y`` with fixed unknowns
  ``X = T_L_M`` and ``Y = T_P_B``: the robot-world/hand-eye problem, solved by
  ``cv2.calibrateRobotWorldHandEye``. It needs rotations about two or more
  axes; the paper's trials turn about one, so in simulation the known
  transforms are used.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation, Slerp

from mmtrack.geometry import quaternions_xyzw, se3, se3_inverse, so3_exp, transforms_from_xyzw
from mmtrack.io.poses import PoseTrack


def as_matrices(track: PoseTrack) -> np.ndarray:
    """(N, 4, 4) homogeneous poses of a track."""
    return transforms_from_xyzw(track.position, track.quaternion)


def from_matrices(body: str, t: np.ndarray, T: np.ndarray, valid: np.ndarray | None = None) -> PoseTrack:
    valid = np.ones(len(t), dtype=bool) if valid is None else valid
    return PoseTrack(body, np.asarray(t, dtype=np.float64), T[:, :3, 3].copy(),
                     quaternions_xyzw(T[:, :3, :3]), valid)


def interpolate(track: PoseTrack, times: np.ndarray, max_gap: float = 0.05) -> PoseTrack:
    """The track at ``times``: linear in position, SLERP in rotation; ``valid`` False where it cannot be.

    A time is valid when it lies between two valid samples no more than
    ``max_gap`` apart.
    """
    good = track.valid & np.all(np.isfinite(track.position), axis=1) & np.all(np.isfinite(track.quaternion), axis=1)
    t = track.t[good]
    times = np.asarray(times, dtype=np.float64)
    out_valid = np.zeros(len(times), dtype=bool)
    position = np.full((len(times), 3), np.nan)
    quaternion = np.full((len(times), 4), np.nan)
    if len(t) >= 2:
        after = np.clip(np.searchsorted(t, times, side="right"), 1, len(t) - 1)
        before = after - 1
        inside = (times >= t[0]) & (times <= t[-1]) & (t[after] - t[before] <= max_gap + 1e-12)
        if inside.any():
            pos = track.position[good]
            weight = (times[inside] - t[before[inside]]) / (t[after[inside]] - t[before[inside]])
            position[inside] = pos[before[inside]] + weight[:, None] * (pos[after[inside]] - pos[before[inside]])
            slerp = Slerp(t, Rotation.from_quat(track.quaternion[good]))
            quaternion[inside] = slerp(times[inside]).as_quat()
            out_valid = inside
    return PoseTrack(track.body, times.copy(), position, quaternion, out_valid)


def relative_truth(camera_body: PoseTrack, target: PoseTrack, T_L_M: np.ndarray, T_P_B: np.ndarray,
                   times: np.ndarray, clock_offset: float = 0.0, max_gap: float = 0.05) -> PoseTrack:
    """``T_L_B = X T_W_M^-1 T_W_P Y`` from the mocap's two rigid bodies, at camera ``times``."""
    mocap_times = np.asarray(times) + clock_offset
    camera = interpolate(camera_body, mocap_times, max_gap)
    body = interpolate(target, mocap_times, max_gap)
    valid = camera.valid & body.valid
    T = np.tile(np.eye(4), (len(times), 1, 1))
    if valid.any():
        A = np.linalg.inv(as_matrices(camera.select(valid))) @ as_matrices(body.select(valid))
        T[valid] = T_L_M @ A @ T_P_B
    result = from_matrices(target.body, np.asarray(times), T, valid)
    result.position[~valid] = np.nan
    return result


def estimate_clock_offset(estimate: PoseTrack, truth: PoseTrack, search: float = 0.1, position_scale: float = 1e-3,
                          rotation_scale: float = 1e-3, max_gap: float = 0.1) -> float:
    """The offset (s) with ``truth clock = estimate clock + offset`` that best aligns the two.

    The *estimate* is interpolated at each truth sample's time minus the
    offset and compared with that raw sample. Interpolating between two noisy
    samples with weights ``w, 1 - w`` averages their noise down to a variance
    of ``(w^2 + (1 - w)^2)`` times one sample's, by an amount that depends on the
    offset; each residual is therefore divided by that factor, or the search
    would prefer offsets that put the samples half-way between the estimate's.
    The cost is the weighted mean squared position error over
    ``position_scale^2`` plus the mean squared rotation angle over
    ``rotation_scale^2``: a turning camera moves the target's position little
    but its orientation a lot. Needs motion: on a static trajectory every
    offset fits.
    """
    good = truth.valid & np.all(np.isfinite(truth.position), axis=1)
    truth = truth.select(good)
    sample_times = estimate.t[estimate.valid]

    def cost(offset: float) -> float:
        times = truth.t - offset
        at = interpolate(estimate, times, max_gap=max_gap)
        both = at.valid
        if both.sum() < 3:
            return 1e9
        after = np.clip(np.searchsorted(sample_times, times[both], side="right"), 1, len(sample_times) - 1)
        w = (times[both] - sample_times[after - 1]) / (sample_times[after] - sample_times[after - 1])
        weight = 1.0 / (w**2 + (1.0 - w) ** 2)
        diff = truth.position[both] - at.position[both]
        dot = np.abs(np.sum(truth.quaternion[both] * at.quaternion[both], axis=1))
        angle = 2 * np.arccos(np.clip(dot, 0.0, 1.0))
        squared = np.sum(diff**2, axis=1) / position_scale**2 + angle**2 / rotation_scale**2
        return float(np.sum(weight * squared) / np.sum(weight))

    # coarse grid first (the cost has local minima when the motion reverses), then refine
    grid = np.linspace(-search, search, 81)
    best = grid[int(np.argmin([cost(g) for g in grid]))]
    step = grid[1] - grid[0]
    result = minimize_scalar(cost, bounds=(best - step, best + step), method="bounded", options={"xatol": 1e-5})
    return float(result.x)


def hand_eye(mocap_relative: np.ndarray, tracked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``tracked_i = X mocap_relative_i Y`` for the fixed X (4x4) and Y (4x4).

    ``mocap_relative_i = T_W_M^-1 T_W_P`` and ``tracked_i = T_L_B``. OpenCV's
    robot-world/hand-eye solver takes ``cTw`` (tracked) and ``gTb``
    (mocap_relative) and returns ``cTg`` (X) and the inverse of Y (checked in the
    tests on synthetic poses).
    """
    R_c = [np.ascontiguousarray(T[:3, :3]) for T in tracked]
    t_c = [np.ascontiguousarray(T[:3, 3:4]) for T in tracked]
    R_g = [np.ascontiguousarray(T[:3, :3]) for T in mocap_relative]
    t_g = [np.ascontiguousarray(T[:3, 3:4]) for T in mocap_relative]
    R_bw, t_bw, R_cg, t_cg = cv2.calibrateRobotWorldHandEye(R_c, t_c, R_g, t_g)
    return se3(R_cg, np.ravel(t_cg)), se3_inverse(se3(R_bw, np.ravel(t_bw)))


def _exp(xi: np.ndarray) -> np.ndarray:
    return se3(so3_exp(xi[:3]), xi[3:])


def hand_eye_least_squares(mocap_relative: np.ndarray, tracked: np.ndarray,
                           start: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """X, Y minimising the pose residuals ``log((X A_i Y)^-1 T_i)`` (rotation in rad, translation in mm).

    OpenCV's closed form needs rotations about at least two axes; a testbed
    whose servo turns the cameras about one axis leaves parts of X and Y
    undetermined, and the linear solution is then arbitrary (metres off).
    Here Levenberg-Marquardt starts from both OpenCV's answer and from
    ``X = T_0 A_0^-1, Y = I`` (the first pair exact), and keeps the better: the
    undetermined parts stay where they start, and they cancel in ``X A Y``,
    which is all an evaluation needs. ``start`` (X, Y) replaces both starts
    (a search over clock offsets warm-starts each solve from the last).
    Returns X, Y and the mean squared residual.
    """
    from scipy.optimize import least_squares

    A, T = np.asarray(mocap_relative), np.asarray(tracked)

    def residuals(params: np.ndarray, X0: np.ndarray, Y0: np.ndarray) -> np.ndarray:
        X, Y = X0 @ _exp(params[:6]), _exp(params[6:]) @ Y0
        E = np.linalg.inv(X @ A @ Y) @ T
        rotation = Rotation.from_matrix(E[:, :3, :3]).as_rotvec()
        return np.concatenate([rotation.ravel(), 1e3 * E[:, :3, 3].ravel()])

    starts = [(T[0] @ np.linalg.inv(A[0]), np.eye(4))] if start is None else [start]
    if start is None:
        try:
            starts.append(hand_eye(A, T))
        except cv2.error:
            pass  # too few poses for OpenCV's solver; the first start serves
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for X0, Y0 in starts:
        fit = least_squares(residuals, np.zeros(12), args=(X0, Y0), method="trf", x_scale=np.r_[[1.0] * 3,
                            [0.1] * 3, [1.0] * 3, [0.1] * 3])
        if best is None or fit.cost < best[0]:
            best = (fit.cost, X0 @ _exp(fit.x[:6]), _exp(fit.x[6:]) @ Y0)
    assert best is not None  # there is always the first start
    return best[1], best[2], 2.0 * best[0] / (6 * len(A))


def rigid_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 rigid transform minimising ``sum |target - T source|^2`` (Umeyama without scale)."""
    from mmtrack.pose import kabsch

    R, t = kabsch(np.asarray(source), np.asarray(target))
    return se3(R, t)
