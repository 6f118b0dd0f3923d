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

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.eval.metrics import summarize
from mmtrack.eval.sync import estimate_clock_offset, interpolate, rigid_alignment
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


def evaluate(estimate: PoseTrack, truth: PoseTrack, offset: float | str = 0.0, align: str = "none",
             max_gap: float = 0.05) -> tuple[list[str], float]:
    """The metrics of one estimated track against its truth; returns report lines and the offset used."""
    valid = estimate.select(estimate.valid)
    if len(valid) == 0:
        raise MmtrackError(f"no valid estimates of '{estimate.body}'")
    if offset == "auto":
        offset = estimate_clock_offset(valid, truth, max_gap=max(max_gap, 0.1))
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
        matched = PoseTrack(matched.body, matched.t, matched.position @ T[:3, :3].T + T[:3, 3],
                            (rotation * Rotation.from_quat(matched.quaternion)).as_quat(), matched.valid)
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
    return lines, offset


def evaluate_files(estimate_path: str, truth_path: str, body: str | None = None, truth_body: str | None = None,
                   offset: float | str = 0.0, align: str = "none", max_gap: float = 0.05) -> list[str]:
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
        report, _ = evaluate(estimate, truth, offset=offset, align=align, max_gap=max_gap)
        lines += report
    return lines
