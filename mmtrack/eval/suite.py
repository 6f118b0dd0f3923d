"""The generalization suite: track generated scenes and score them against the truth and the Cramér–Rao bound.

Each scene of :mod:`mmtrack.sim.generalization` (a random rig, bodies, range,
motion) is rendered, tracked twice — per frame (``smoother: none``) and with the
smoother at its defaults — and scored per body:

* **tracked**: frames with a valid estimate among the frames where at least
  three of its markers are in view of both cameras;
* **flips**: frames with a rotation error above 0.2 rad;
* **efficiency**: the per-frame solver's median position error over the median
  error an efficient estimator would make, ``|N(0, C)|`` with C the pose's
  Cramér–Rao bound from the frames' own pixels (:func:`mmtrack.sim.cramer_rao.pose_cramer_rao`);
* **smoothing**: the lag-smoothed RMSE over the per-frame RMSE (smooth motion);
* **NEES**: the mean normalised error of the filtered estimates (6 when honest);
* **re-acquisition**: frames from a jump to the first valid estimate after it;
* **false rejections**: frames a followed body was not followed although it
  was in view and had not jumped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from mmtrack.bodies import BodyModel
from mmtrack.config import SmootherConfig, TrackerConfig
from mmtrack.eval.harness import track_frames
from mmtrack.eval.metrics import pose_error
from mmtrack.sim.cramer_rao import pose_cramer_rao
from mmtrack.sim.generalization import GeneratedScene, generate_scene
from mmtrack.sim.nir import NirRenderer
from mmtrack.sim.record import render_frames
from mmtrack.tracker import Tracker

#: a rotation error above this is a wrong identification (a flip), not noise
FLIP_RADIANS = 0.2
#: an estimate this many of its sigmas off the truth after a jump does not count as re-acquired
REACQUIRED_SIGMAS = 5.0


@dataclass
class BodyScore:
    """One body of one scene."""

    scene: str
    body: str
    kind: str
    distance: float  # median distance to the cameras, m
    visible: int  # frames with >= 3 markers in view of both cameras
    tracked: float  # smoother's valid estimates / visible
    tracked_per_frame: float
    flips: int  # smoother (filtered) frames with rotation error > 0.2 rad
    flips_per_frame: int
    efficiency: float  # per-frame median position error / the CRB's
    smoothing: float  # smoothed / per-frame position RMSE
    nees: float  # filtered, mean
    nees_count: int
    reacquire: list[int] = field(default_factory=list)  # frames after each jump
    false_rejections: int = 0
    followed_frames: int = 0
    p_rmse_filtered: float = float("nan")
    p_rmse_per_frame: float = float("nan")

    def line(self) -> str:
        reacquire = max(self.reacquire) if self.reacquire else "-"
        return (f"  {self.scene} {self.body:<5s} {self.kind:<6s} {self.distance:5.2f} m  tracked "
                f"{100 * self.tracked:5.1f}% (per-frame {100 * self.tracked_per_frame:5.1f}%)  flips "
                f"{self.flips}/{self.flips_per_frame}  eff {self.efficiency:5.2f}  smooth {self.smoothing:5.2f}  "
                f"NEES {self.nees:5.2f}  reacq {reacquire}  rejections {self.false_rejections}/{self.followed_frames}"
                f"  p_rmse {1e3 * self.p_rmse_filtered:6.2f} mm (per-frame {1e3 * self.p_rmse_per_frame:6.2f})")


def _median_norm(covariance: np.ndarray, rng: np.random.Generator, samples: int = 400) -> float:
    """Median of |e| for e ~ N(0, covariance)."""
    e = rng.multivariate_normal(np.zeros(len(covariance)), covariance, samples)
    return float(np.median(np.linalg.norm(e, axis=1)))


def _crb_times(scene: GeneratedScene, every: int) -> list[int]:
    """Frames at which to compute the bound: each held pose once, else every ``every`` frames."""
    if scene.kind == "hold":
        return sorted({0, *scene.jumps})
    return list(range(0, scene.frames, every))


def score_scene(scene: GeneratedScene, seed: int | None = None, config: TrackerConfig | None = None,
                crb_every: int = 6, tracked_bodies: list[BodyModel] | None = None) -> list[BodyScore]:
    """Render, track per frame and with the smoother, and score every body (see the module docstring).

    ``tracked_bodies``: the body models the trackers are given, when they are not the scene's own (a body file
    with errors, or refined from another take), in the scene's body frames.
    """
    seed = scene.seed if seed is None else seed
    frames = list(render_frames(scene, scene.rig, seed=seed))
    config = config or TrackerConfig()
    models = tracked_bodies or scene.bodies
    per_frame_run = track_frames(Tracker(scene.rig, models, TrackerConfig(**{
        **config.__dict__, "smoother": SmootherConfig(enabled=False)})), frames)
    smoother = Tracker(scene.rig, models, config)
    smoother.keep_smoothed()
    smoother_run = track_frames(smoother, frames)
    decisions = smoother_run.decisions
    renderer = NirRenderer(scene.rig, scene.settings)
    rng = np.random.default_rng(seed)
    scores = []
    for body, scene_body in zip(scene.bodies, scene.scene_bodies(), strict=True):
        lever = float(np.linalg.norm(body.markers, axis=1).max())
        bound_at = {k: pose_cramer_rao(renderer, scene_body, float(frames[k].t), lever) for k in _crb_times(
            scene, crb_every)}
        bound_keys = np.array(sorted(bound_at))
        visible = np.array([scene.visibility(body.name, f.t).both >= 3 for f in frames])
        errors: dict[str, list[np.ndarray]] = {"frame": [], "filtered": [], "smoothed": []}
        tracked = {"frame": 0, "filtered": 0}
        flips = {"frame": 0, "filtered": 0}
        expected_median, nees = [], []
        for k, frame in enumerate(frames):
            truth = frame.truth[body.name]
            if not visible[k]:
                continue
            for label, run in (("frame", per_frame_run), ("filtered", smoother_run)):
                e = run.filtered.get((body.name, k))
                if e is None or not e.valid:
                    continue
                error = pose_error(e.position, e.rotation, truth)
                tracked[label] += 1
                flips[label] += int(np.linalg.norm(error[3:]) > FLIP_RADIANS)
                errors[label].append(error)
                if label == "frame":
                    nearest = int(bound_keys[np.argmin(np.abs(bound_keys - k))])
                    expected_median.append(_median_norm(bound_at[nearest][:3, :3], rng))
                elif np.linalg.norm(error[3:]) <= FLIP_RADIANS:
                    nees.append(float(error @ np.linalg.solve(e.covariance, error)))
            e = smoother_run.smoothed.get((body.name, k))
            if e is not None:
                errors["smoothed"].append(pose_error(e.position, e.rotation, truth))
        reacquire = []
        for jump in sorted(scene.jumps):
            for lag in range(0, len(frames) - jump):
                e = smoother_run.filtered.get((body.name, jump + lag))
                if e is not None and e.valid:
                    error = pose_error(e.position, e.rotation, frames[jump + lag].truth[body.name])
                    if error @ np.linalg.solve(e.covariance, error) <= REACQUIRED_SIGMAS**2 * 6:
                        reacquire.append(lag)
                        break
            else:
                reacquire.append(len(frames) - jump)
        followed = rejected = 0
        for k in range(1, len(frames)):
            if not visible[k] or k in scene.jumps or body.name not in decisions[k]:
                continue
            if decisions[k][body.name] in ("acquire",):
                continue
            followed += 1
            rejected += int(decisions[k][body.name] != "follow")
        frame_errors = np.array(errors["frame"]).reshape(-1, 6)
        efficiency = (float(np.median(np.linalg.norm(frame_errors[:, :3], axis=1)) / np.median(expected_median))
                      if len(frame_errors) else float("nan"))
        rmse = {label: float(np.sqrt(np.mean(np.sum(np.array(v).reshape(-1, 6)[:, :3] ** 2, axis=1))))
                if len(v) else float("nan") for label, v in errors.items()}
        count = max(int(visible.sum()), 1)
        distances = [np.linalg.norm(f.truth[body.name][:3, :3] @ body.markers.mean(axis=0)
                                    + f.truth[body.name][:3, 3]) for f in frames]
        scores.append(BodyScore(
            scene=scene.name, body=body.name, kind=scene.kind, distance=float(np.median(distances)),
            visible=int(visible.sum()), tracked=tracked["filtered"] / count, tracked_per_frame=tracked["frame"] / count,
            flips=flips["filtered"], flips_per_frame=flips["frame"], efficiency=efficiency,
            smoothing=rmse["smoothed"] / rmse["frame"] if rmse["frame"] > 0 else float("nan"),
            nees=float(np.mean(nees)) if nees else float("nan"), nees_count=len(nees), reacquire=reacquire,
            false_rejections=rejected, followed_frames=followed, p_rmse_filtered=rmse["filtered"],
            p_rmse_per_frame=rmse["frame"]))
    return scores


def _quantiles(values: list[float]) -> str:
    v = np.array([x for x in values if np.isfinite(x)])
    if len(v) == 0:
        return "-"
    return (f"median {np.median(v):5.2f}  10% {np.percentile(v, 10):5.2f}  90% {np.percentile(v, 90):5.2f}  "
            f"max {v.max():5.2f}")


def run_suite(count: int, frames: int = 30, first_seed: int = 0, verbose: bool = True) -> list[str]:
    """Score ``count`` generated scenes; the per-body lines, then the distributions against the targets."""
    lines = [f"generalization: {count} generated scenes of {frames} frames (seeds {first_seed}-"
             f"{first_seed + count - 1}): random rigs, bodies, ranges, motion; default settings"]
    scores: list[BodyScore] = []
    start = time.perf_counter()
    for seed in range(first_seed, first_seed + count):
        scene = generate_scene(seed, frames)
        if verbose:
            lines.append(f"  {scene.name}: {scene.description}")
        for score in score_scene(scene):
            scores.append(score)
            if verbose:
                lines.append(score.line())
    tracked = [s.tracked for s in scores]
    smooth = [s.smoothing for s in scores if s.kind == "smooth"]
    reacquire = [lag for s in scores for lag in s.reacquire]
    rejections = sum(s.false_rejections for s in scores)
    followed = sum(s.followed_frames for s in scores)
    lines += [
        f"  {len(scores)} bodies in {time.perf_counter() - start:.0f} s",
        f"  tracked (smoother)        {_quantiles(tracked)}   >= 99% in "
        f"{100 * np.mean(np.array(tracked) >= 0.99):.0f}% of bodies (target: all)",
        f"  tracked (per frame)       {_quantiles([s.tracked_per_frame for s in scores])}",
        f"  flips > 0.2 rad           smoother {sum(s.flips for s in scores)}, per frame "
        f"{sum(s.flips_per_frame for s in scores)} frames (target 0)",
        f"  per-frame efficiency      {_quantiles([s.efficiency for s in scores])}   <= 1.2 in "
        f"{100 * np.mean(np.array([s.efficiency for s in scores]) <= 1.2):.0f}% (target: all)",
        f"  smoothed / per frame      {_quantiles(smooth)}   <= 0.8 in "
        f"{100 * np.mean(np.array(smooth) <= 0.8) if smooth else 0:.0f}% of smooth-motion bodies (target: all)",
        f"  NEES (filtered)           {_quantiles([s.nees for s in scores])}   pooled "
        f"{np.nansum([s.nees * s.nees_count for s in scores]) / max(sum(s.nees_count for s in scores), 1):.2f} "
        f"(target 4-8)",
        f"  re-acquisition after a jump: {len(reacquire)} jumps, "
        f"{'max ' + str(max(reacquire)) if reacquire else '-'} frames, within 2 in "
        f"{100 * np.mean(np.array(reacquire) <= 2) if reacquire else 0:.0f}%",
        f"  false rejections          {rejections} of {followed} followed frames (gate p = 1e-6)",
    ]
    return lines


def run_refinement_suite(count: int = 20, frames: int = 30, take_frames: int = 300, first_seed: int = 0,
                         error_m: float = 0.003) -> list[str]:
    """Tracking with refined body files against the exact ones, on generated scenes.

    Per scene, every body's file gets each marker moved by ``error_m`` in a
    random direction. It is refined (:func:`mmtrack.body_calibration.refine_body`)
    on a separate take of ``take_frames`` frames of the same rig and bodies (other
    noise), expressed in the scene's body frame (the file's frame is the user's
    choice, and a tracking error against the truth would otherwise measure
    it), then the scene is scored with the exact, the wrong and the refined
    files.
    """
    from mmtrack.body_calibration import observe_body, refine_body
    from mmtrack.errors import MmtrackError
    from mmtrack.io.sources import StereoFrame
    from mmtrack.pose import kabsch
    from mmtrack.sim.generalization import generate_scenes

    config = TrackerConfig()
    totals: dict[str, list[float]] = {"exact": [], "file": [], "refined": []}
    scenes: list[str] = []  # the scene of each body scored
    marker_errors, skipped = [], 0
    for scene in generate_scenes(count, frames=frames, first_seed=first_seed):
        take_scene = generate_scene(scene.seed, frames=take_frames)
        take = [StereoFrame(f.index, f.t, f.left, f.right)
                for f in render_frames(take_scene, take_scene.rig, seed=scene.seed + 1_000_003)]
        rng = np.random.default_rng(scene.seed + 7)
        wrong, refined = [], []
        try:
            for body in scene.bodies:
                offsets = rng.normal(size=body.markers.shape)
                file = replace(body, markers=body.markers + error_m * offsets /
                               np.linalg.norm(offsets, axis=1)[:, None])
                result = refine_body(observe_body(take, scene.rig, file, config), scene.rig, file, config)
                R, t = kabsch(result.body.markers, body.markers)
                markers = result.body.markers @ R.T + t
                marker_errors.extend(np.linalg.norm(markers - body.markers, axis=1))
                wrong.append(file)
                refined.append(replace(body, markers=markers, marker_sigma=result.body.marker_sigma))
        except MmtrackError:
            skipped += 1  # the take did not show a body often enough to refine it
            continue
        for label, models in (("exact", None), ("file", wrong), ("refined", refined)):
            totals[label] += [s.p_rmse_filtered for s in score_scene(scene, config=config, tracked_bodies=models)]
        scenes += [scene.name] * len(scene.bodies)
    exact, with_file, with_refined = (np.array(totals[k]) for k in ("exact", "file", "refined"))
    ok = np.isfinite(exact) & np.isfinite(with_refined)
    lost = int(np.sum(ok & ~np.isfinite(with_file)))
    errors = np.array(marker_errors)
    ratio = with_refined[ok] / exact[ok]
    worst = scenes[int(np.argmax(np.where(ok, with_refined / np.where(ok, exact, 1.0), 0.0)))]
    return [f"refinement: {count} generated scenes ({skipped} skipped: a body found in too few frames of its "
            f"take), markers moved {1e3 * error_m:g} mm in the file, refined on another take of {take_frames} frames",
            f"  refined markers: median error {1e3 * np.median(errors):.3f} mm, 90% "
            f"{1e3 * np.quantile(errors, 0.9):.3f} mm, max {1e3 * errors.max():.3f} mm ({len(errors)} markers)",
            f"  filtered position RMSE summed over {ok.sum()} bodies: exact markers {1e3 * exact[ok].sum():.2f} mm, "
            f"refined {1e3 * with_refined[ok].sum():.2f} mm (refined / exact "
            f"{with_refined[ok].sum() / exact[ok].sum():.3f}); the wrong file tracked {ok.sum() - lost} of them at all",
            f"  per body, refined / exact: median {np.median(ratio):.3f}, within 10 % for "
            f"{int(np.sum(ratio <= 1.1))} of {ok.sum()}, worst {np.max(ratio):.2f} ({worst})"]
