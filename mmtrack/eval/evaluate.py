"""`mmtrack eval`: any pose file against any ground truth, with the paper's metrics.

Estimates: our CSV or TUM. Ground truth: TUM, our CSV (or a simulator's
``truth.csv``), or an OptiTrack Motive CSV export. The truth is interpolated at
each estimate's time (linear / SLERP), optionally after a clock offset (given,
or found with ``--offset auto`` on a moving trajectory), and optionally after a
rigid alignment of the two frames (``--align rigid``, Umeyama without scale, as
``evo_ape -a``) when they are not expressed in the same frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mmtrack.errors import InputFileError, MmtrackError, hint
from mmtrack.eval.metrics import relative_pose_errors, summarize
from mmtrack.eval.sync import (
    as_matrices,
    estimate_clock_offset,
    from_matrices,
    hand_eye_least_squares,
    interpolate,
    relative_truth,
    rigid_alignment,
)
from mmtrack.io.motive import read_motive_csv
from mmtrack.io.poses import PoseTrack, read_pose_csv, read_tum


def _is_motive(path: Path) -> bool:
    try:
        with path.open(encoding="utf-8-sig") as handle:
            return handle.read(16).startswith("Format Version")
    except OSError:
        return False
    except UnicodeDecodeError:
        raise InputFileError(path, "not a text file (a CSV, TUM or Motive export was expected)") from None


def load_tracks(path: str | Path) -> dict[str, PoseTrack]:
    """Every body's track in a pose file of any supported kind."""
    path = Path(path)
    if not path.exists():
        raise InputFileError(path, "no such file")
    if path.suffix.lower() == ".tum":
        track = read_tum(path)
        return {track.body: track}
    if _is_motive(path):
        return read_motive_csv(path).rigid_bodies
    with path.open(encoding="utf-8") as handle:
        first = handle.readline()
    if first.startswith("t,") or ",body," in first:
        return read_pose_csv(path)
    track = read_tum(path)  # TUM under another ending
    return {track.body: track}


def _pick(tracks: dict[str, PoseTrack], name: str | None, path: str, what: str) -> PoseTrack:
    if name is not None:
        if name not in tracks:
            raise InputFileError(path, f"has no {what} named {name!r} (it has: {', '.join(tracks)})")
        return tracks[name]
    if len(tracks) != 1:
        raise MmtrackError(f"{path} holds {len(tracks)} {what}s ({', '.join(tracks)}); choose one")
    return next(iter(tracks.values()))


#: how far ``--offset auto`` searches, seconds either way
OFFSET_SEARCH_S = 0.1


def _searched_offset(estimate: PoseTrack, truth: PoseTrack, max_gap: float, source: str) -> float:
    """The clock offset that best aligns the two tracks (in the same frame), with a hint when it is at the edge
    of the search: the true offset is then further out, and the figures at this one are meaningless."""
    offset = estimate_clock_offset(estimate, truth, search=OFFSET_SEARCH_S, max_gap=max(max_gap, 0.1))
    if abs(offset) > 0.97 * OFFSET_SEARCH_S:
        hint(source, f"the clock offset search stopped at its limit ({1e3 * offset:+.1f} ms of "
                     f"±{1e3 * OFFSET_SEARCH_S:.0f} ms): the offset is larger, or the frames differ; give --offset")
    return offset


def camera_body_truth(estimate: PoseTrack, camera_body: PoseTrack, target: PoseTrack, offset: float | str,
                      max_gap: float, source: str = "truth") -> tuple[PoseTrack, float, np.ndarray, np.ndarray]:
    """The target's truth in the left camera's frame, from a mocap that tracks the camera assembly too.

    ``T_L_B = X (T_W_M^-1 T_W_P) Y``: X (left camera from the assembly's mocap
    body) and Y (the target's mocap body to its body frame) are solved as a
    robot-world/hand-eye problem against the estimates (:func:`hand_eye_least_squares`).
    With ``offset='auto'`` the clock offset is searched *after* that
    alignment (a search across frames that differ finds nothing), the two
    iterated until the offset settles. Where the cameras turn about one axis
    only, a clock offset and the hand-eye transforms partly trade off (a late
    clock looks like a displaced camera): give the offset when it is known.
    Returns the truth at the mocap's own times (on its clock), the offset, X and Y.
    """
    valid = estimate.select(estimate.valid)
    relative = relative_truth(camera_body, target, np.eye(4), np.eye(4), camera_body.t, max_gap=max_gap)
    solved: dict[float, tuple[np.ndarray, np.ndarray, float]] = {}

    def solve(delta: float) -> tuple[np.ndarray, np.ndarray, float]:
        if delta not in solved:
            at = interpolate(relative, valid.t + delta, max_gap=max_gap)
            if at.valid.sum() < 3:
                return np.eye(4), np.eye(4), np.inf
            start = solved[min(solved, key=lambda d: abs(d - delta))][:2] if solved else None
            solved[delta] = hand_eye_least_squares(as_matrices(at.select(at.valid)),
                                                   as_matrices(valid.select(at.valid)), start)
        return solved[delta]

    if offset == "auto":
        # searched in the camera frame, after the hand-eye solve, and the two iterated until the offset settles
        current = 0.0
        for _ in range(6):
            X, Y, cost = solve(current)
            if not np.isfinite(cost):
                break
            in_camera = from_matrices(target.body, relative.t, X @ as_matrices(relative) @ Y, relative.valid)
            previous, current = current, _searched_offset(valid, in_camera, max_gap, source)
            if abs(current - previous) < 1e-4:
                break
    else:
        current = float(offset)
    X, Y, cost = solve(current)
    if not np.isfinite(cost):
        raise MmtrackError(f"{source}: fewer than three estimates fall inside the mocap's time range (check --offset)")
    in_camera = from_matrices(target.body, relative.t, X @ as_matrices(relative) @ Y, relative.valid)
    return in_camera, current, X, Y


def evaluate(estimate: PoseTrack, truth: PoseTrack, offset: float | str = 0.0, align: str = "none",
             max_gap: float = 0.05, source: str = "truth", rpe_delta: int = 1) -> tuple[list[str], float]:
    """The metrics of one estimated track against its truth; returns report lines and the offset used.

    The RPE pairs matched poses ``rpe_delta`` apart in the list of matched poses, consecutive pairs as evo's
    ``rpe --delta N --delta_unit f`` forms them: across a gap in the estimate a pair spans the gap, as in evo.

    With ``align='rigid'`` and ``offset='auto'`` the offset is searched after the rigid alignment (the frames
    differ, and a search across different frames finds nothing), the two iterated until the offset settles."""
    valid = estimate.select(estimate.valid)
    if len(valid) == 0:
        raise MmtrackError(f"no valid estimates of '{estimate.body}'")
    if offset == "auto" and align == "rigid":
        offset = 0.0
        for _ in range(6):
            at = interpolate(truth, valid.t + offset, max_gap=max_gap)
            if at.valid.sum() < 3:
                break
            T = rigid_alignment(valid.position[at.valid], at.position[at.valid])
            moved = _moved(valid, T)
            previous, offset = offset, _searched_offset(moved, truth, max_gap, source)
            if abs(offset - previous) < 1e-4:
                break
    elif offset == "auto":
        offset = _searched_offset(valid, truth, max_gap, source)
    offset = float(offset)
    at = interpolate(truth, valid.t + offset, max_gap=max_gap)
    matched = valid.select(at.valid)
    reference = at.select(at.valid)
    if len(matched) == 0:
        raise MmtrackError("no estimate falls inside the ground truth's time range (check --offset)")
    lines = []
    if align == "rigid":
        T = rigid_alignment(matched.position, reference.position)
        rotation = Rotation.from_matrix(T[:3, :3])
        matched = _moved(matched, T)
        lines.append(f"  aligned rigidly: rotation {np.rad2deg(rotation.magnitude()):.3f} deg, "
                     f"translation {np.linalg.norm(T[:3, 3]):.4f} m")
    summary = summarize(reference.position, reference.quaternion, matched.position, matched.quaternion,
                        detection_rate=len(valid) / max(len(estimate), 1))
    mean, std = 100 * summary.axis_mean, 100 * summary.axis_std
    lines = [
        f"{estimate.body}: {summary.n} poses matched to the truth ({len(estimate)} in the file, "
        f"{100 * summary.detection_rate:.1f} % valid), clock offset {1e3 * offset:.2f} ms",
        *lines,
        f"  p_rmse      {100 * summary.p_rmse:.3f} cm",
        "  x, y, z     " + "   ".join(f"{m:+.3f} ± {s:.3f}" for m, s in zip(mean, std, strict=True))
        + " cm  (mean error ± std per axis)",
        f"  q_err       {summary.q_err:.4f} rad  (the paper's mean arccos|q1.q2|, half the rotation angle)",
        f"  rotation    {summary.geodesic_mean:.4f} rad = {np.rad2deg(summary.geodesic_mean):.3f} deg"
        "  (mean geodesic angle, 2 arccos|q1.q2|)",
    ]
    if len(matched) > rpe_delta:
        translation, angle = relative_pose_errors(reference.position, reference.quaternion, matched.position,
                                                  matched.quaternion, rpe_delta)
        lines.append(f"  rpe         {100 * _rms(translation):.3f} cm, {np.rad2deg(_rms(angle)):.3f} deg rmse, poses "
                     f"{rpe_delta} apart ({len(translation)} pairs; max "
                     f"{100 * translation.max():.3f} cm, {np.rad2deg(angle.max()):.3f} deg)")
    return lines, offset


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def _moved(track: PoseTrack, T: np.ndarray) -> PoseTrack:
    """The track moved by the rigid transform T (applied on the left)."""
    rotation = Rotation.from_matrix(T[:3, :3])
    return PoseTrack(track.body, track.t, track.position @ T[:3, :3].T + T[:3, 3],
                     (rotation * Rotation.from_quat(track.quaternion)).as_quat(), track.valid)


def evaluate_files(estimate_path: str, truth_path: str, body: str | None = None, truth_body: str | None = None,
                   offset: float | str = 0.0, align: str = "none", max_gap: float = 0.05,
                   camera_body: str | None = None, rpe_delta: int = 1) -> list[str]:
    estimates = load_tracks(estimate_path)
    truths = load_tracks(truth_path)
    names = [body] if body is not None else list(estimates)
    lines = []
    for name in names:
        estimate = _pick(estimates, name, estimate_path, "body")
        if truth_body is not None:
            truth = _pick(truths, truth_body, truth_path, "body")
        elif name in truths:
            truth = truths[name]
        else:
            truth = _pick(truths, None, truth_path, "body")
        if camera_body is not None:
            if align != "none":
                raise MmtrackError("--camera-body aligns the frames itself (hand-eye); leave out --align")
            camera = _pick(truths, camera_body, truth_path, "rigid body")
            truth, found, X, Y = camera_body_truth(estimate, camera, truth, offset, max_gap, truth_path)
            report, _ = evaluate(estimate, truth, offset=found, max_gap=max_gap, source=truth_path,
                                 rpe_delta=rpe_delta)
            report.insert(1, f"  hand-eye: left camera {100 * np.linalg.norm(X[:3, 3]):.2f} cm from "
                             f"'{camera_body}''s mocap frame, body frame {100 * np.linalg.norm(Y[:3, 3]):.2f} cm "
                             f"from '{truth.body}''s")
        else:
            report, _ = evaluate(estimate, truth, offset=offset, align=align, max_gap=max_gap, source=truth_path,
                                 rpe_delta=rpe_delta)
        lines += report
    return lines
