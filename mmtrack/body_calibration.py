"""Rigid bodies without a ruler: define a body from a recording, refine its markers, check a body file.

**Define** (``mmtrack bodies define``): the markers of the new body are
triangulated in every frame and given persistent identities
(:class:`~mmtrack.marker_tracks.MarkerTracker`). The set of identities seen
together most often is the body. Its per-frame point sets are brought onto
one shape by generalised Procrustes analysis (each frame rigidly aligned to
the mean shape, the mean recomputed, until it stops moving), and the mean is
expressed in a body frame:

- by default, origin at the marker centroid, x along the largest principal
  direction, z along the smallest (the plate's normal), pointing away from the
  cameras, so that the markers face the cameras along -z (the default
  ``normal``);
- with ``frame=(a, b, c)``, origin at marker a, x towards b, and the xy-plane
  through c (c at positive y).

Each marker's uncertainty is the scatter of its aligned positions over the
frames divided by sqrt(N): the standard error of the mean.

**Refine** (``mmtrack bodies refine``): a batch GTSAM problem over a recording of
the body in motion. It has one pose per frame and the marker positions as
shared unknowns, with the tracker's own stereo and single-camera projection
factors and robust kernel (:class:`~mmtrack.factors.MeasurementFactors`). The
gauge (the body frame is unobservable) is fixed by holding the first pose,
then moving the solution onto the file's frame by the rigid fit to the file's
markers. Its covariance is projected onto the shape, with the six
rigid-motion directions removed, which is what "in the file's frame" can
mean. Levenberg–Marquardt is run twice: with the markers held at the file's
values (the reprojection RMS *before*) and with them free (*after*).
A flat body far away has two minima of its pose in each frame, and the
frames' fits land in either: each stretch of the take between jumps is
followed through one minimum (:func:`pose_paths`), and each stretch's minimum
is the one whose adjustment has the smaller chi-square.

**Check** (``mmtrack bodies check``): the body refined from the recording,
fitted to the file's frame by the markers that agree with the file (the worst
is left out while it is off: a marker that moved then shows alone), and how
often each marker was found. A marker
off by more than five sigmas (and half a millimetre), or no longer found, is
flagged.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from mmtrack.bodies import BodyModel, candidate_assignments
from mmtrack.config import TrackerConfig
from mmtrack.errors import MmtrackError
from mmtrack.factors import MeasurementFactors
from mmtrack.geometry import rotation_angle, se3
from mmtrack.io.sources import StereoFrame
from mmtrack.marker_tracks import MarkerTracker
from mmtrack.observation import BodyObservation
from mmtrack.pipeline import FramePipeline
from mmtrack.pose import PoseFit, fit_pose_candidates, kabsch
from mmtrack.rig import StereoRig
from mmtrack.smoother import contract_to_gtsam

#: the detector's residual bias, pixels: pixel locking and the disc model's approximation leave a few hundredths
#: of a pixel that do not average out over frames (a refinement with the exact markers moves them by 0.013 px x
#: Z/f). Added, at the recording's median depth, to every written marker sigma: the formal one is several times
#: smaller than the error.
SYSTEMATIC_PX = 0.01
#: fewer frames than this showing the body make no definition or refinement worth writing
MIN_FRAMES = 10
#: refine/check identify the body by distances alone, this loose: a file being refined may be millimetres off
REFINE_DISTANCE_TOLERANCE = 0.010
#: check: a marker found in fewer than this fraction of the frames that show its body has fallen off (or moved)
MIN_SEEN_FRACTION = 0.2
#: check: a marker whose correction exceeds this many sigmas, and MOVED_FLOOR_M, has moved
MOVED_SIGMAS = 5.0
MOVED_FLOOR_M = 0.0005


# --------------------------------------------------------------------------
# define
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class MarkerSighting:
    """One frame's triangulated markers with their persistent identities."""

    t: float
    ids: np.ndarray  # (N,)
    points: np.ndarray  # (N, 3) left camera frame, metres
    depth_diameter: np.ndarray  # (N,) the blob's diameter in pixels times its depth over the focal length: metres


def sight_markers(frames: Iterable[StereoFrame], rig: StereoRig, config: TrackerConfig) -> list[MarkerSighting]:
    """Triangulate every frame's markers and give them identities that persist across frames."""
    pipeline = FramePipeline(rig, [], config)
    identities = MarkerTracker(config.markers.process_noise, gate_m=config.markers.gate_m)
    focal = float(rig.left.K[0, 0])
    sightings = []
    for frame in frames:
        _, _, _, points = pipeline.markers(frame.left, frame.right)
        ids = identities.update(points.points, frame.t)
        diameter = 2.0 * points.radius_px * points.points[:, 2] / focal
        sightings.append(MarkerSighting(frame.t, ids, points.points.copy(), diameter))
    return sightings


def mean_shape(shapes: np.ndarray, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Generalised Procrustes analysis of (N, M, 3) point sets: the mean shape, and every set aligned to it.

    The mean starts as the first set (so it stays in that frame's coordinates)
    and is recomputed from the sets rigidly aligned to it until it moves less
    than a nanometre.
    """
    mean = shapes[0].copy()
    aligned = shapes.copy()
    for _ in range(iterations):
        for k, shape in enumerate(shapes):
            R, t = kabsch(shape, mean)
            aligned[k] = shape @ R.T + t
        new_mean = aligned.mean(axis=0)
        R, t = kabsch(new_mean, shapes[0])  # keep the mean in the first frame's coordinates (no drift)
        new_mean = new_mean @ R.T + t
        moved = np.abs(new_mean - mean).max()
        mean = new_mean
        if moved < 1e-9:
            break
    return mean, aligned


def body_axes(shape: np.ndarray, frame: tuple[int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Origin and rotation (columns = body axes in the shape's coordinates) of the body frame (see the module)."""
    if frame is not None:
        a, b, c = (shape[i] for i in frame)
        x = (b - a) / np.linalg.norm(b - a)
        z = np.cross(x, c - a)
        if np.linalg.norm(z) < 1e-9:
            raise MmtrackError(f"markers {frame} are collinear: they cannot define a frame")
        z /= np.linalg.norm(z)
        return a, np.column_stack([x, np.cross(z, x), z])
    centre = shape.mean(axis=0)
    _, _, Vt = np.linalg.svd(shape - centre)
    x, z = Vt[0], Vt[2]
    if z @ centre < 0:  # z away from the cameras (the shape is in camera coordinates)
        z = -z
    local_x = (shape - centre) @ x
    if local_x[np.argmax(np.abs(local_x))] < 0:  # the marker farthest along x on its positive side
        x = -x
    return centre, np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class DefinedBody:
    body: BodyModel
    frames: int  # frames that showed the whole set
    set_counts: list[tuple[int, int]]  # (markers, frames) of the most frequent identity sets, for the report
    distances_median: np.ndarray  # (M, M) per-frame median distances between the markers


def systematic_sigma(depth: float, focal: float) -> float:
    """Metres per axis that :data:`SYSTEMATIC_PX` of detection bias makes at ``depth``."""
    return SYSTEMATIC_PX * depth / focal


def define_body(sightings: Sequence[MarkerSighting], name: str, body_id: int, focal: float,
                frame: tuple[int, int, int] | None = None, diameter: float | None = None,
                marker_type: str = "disc", tolerance: float = 0.006) -> DefinedBody:
    """A body from the marker set seen together most often (see the module's notes)."""
    counts = Counter(frozenset(s.ids.tolist()) for s in sightings if len(s.ids) >= 3)
    if not counts:
        raise MmtrackError("no frame shows three or more markers: nothing to define a body from")
    # the most frequent set; among equally frequent ones the larger
    chosen, _ = max(counts.items(), key=lambda item: (item[1], len(item[0])))
    ids = sorted(chosen)
    used = [s for s in sightings if chosen <= set(s.ids.tolist())]
    if len(used) < 3:
        raise MmtrackError(f"the markers seen together most often ({len(ids)}) are together in only {len(used)} "
                           f"frames; at least {MIN_FRAMES} are needed")
    template = np.array([[s.points[list(s.ids).index(i)] for i in ids] for s in used])
    shapes = _frames_of_shape(sightings, mean_shape(template)[0], tolerance)
    if len(shapes) < MIN_FRAMES:
        raise MmtrackError(f"the markers seen together most often ({len(ids)}) are found together in only "
                           f"{len(shapes)} frames; at least {MIN_FRAMES} are needed")
    used_diameters = np.concatenate([d for _, d in shapes])
    stacked = np.array([points for points, _ in shapes])
    mean, aligned = mean_shape(stacked)
    origin, axes = body_axes(mean)
    markers = (mean - origin) @ axes
    # a stable order: counter-clockwise around the body's z from +x (the order `frame` indices refer to)
    order = np.argsort(np.mod(np.arctan2(markers[:, 1], markers[:, 0]), 2 * np.pi))
    mean, aligned, stacked = mean[order], aligned[:, order], stacked[:, order]
    if frame is not None:
        if max(frame) >= len(order) or len(set(frame)) != 3:
            raise MmtrackError(f"a body frame needs three different marker numbers below {len(order)}, got {frame}")
        origin, axes = body_axes(mean, frame)
    markers = (mean - origin) @ axes
    scatter = (aligned - mean) @ axes  # each frame's markers, in the body frame, about their mean
    depth = float(np.median(stacked[:, :, 2]))
    sigma = np.hypot(scatter.std(axis=0, ddof=1) / np.sqrt(len(stacked)), systematic_sigma(depth, focal))
    if diameter is None:
        diameter = float(np.median(used_diameters))
    distances = np.median(np.linalg.norm(stacked[:, :, None] - stacked[:, None, :], axis=3), axis=0)
    body = BodyModel(name, body_id, markers, diameter, marker_type, marker_sigma=sigma)
    top = [(len(s), n) for s, n in counts.most_common(3)]
    return DefinedBody(body, len(stacked), top, distances)


def _frames_of_shape(sightings: Sequence[MarkerSighting], shape: np.ndarray,
                     tolerance: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every frame's points that form ``shape`` (all its markers, distances within ``tolerance``), in its order.

    Identities from frame-to-frame tracking break when a marker is lost for a
    moment, and the same markers come back under new ones; the shape is what
    stays. A frame where the shape fits two ways (a symmetric body) is used only
    when one fits much better.
    """
    model = np.linalg.norm(shape[:, None] - shape[None], axis=2)
    found = []
    for s in sightings:
        if len(s.points) < len(shape):
            continue
        observed = np.linalg.norm(s.points[:, None] - s.points[None], axis=2)
        options = candidate_assignments(model, observed, np.ones(len(s.points), bool),
                                        np.full(observed.shape, tolerance), len(shape), limit=2)
        complete = [o for o in options if len(o[0]) == len(shape)]
        if not complete or (len(complete) > 1 and complete[0][2] > 0.5 * complete[1][2]):
            continue
        markers, points, _ = complete[0]
        order = np.array(points)[np.argsort(markers)]
        found.append((s.points[order], s.depth_diameter[order]))
    return found


# --------------------------------------------------------------------------
# refine and check
# --------------------------------------------------------------------------
def observe_body(frames: Iterable[StereoFrame], rig: StereoRig, body: BodyModel, config: TrackerConfig,
                 tolerance: float = REFINE_DISTANCE_TOLERANCE) -> list[tuple[float, BodyObservation]]:
    """The frames where the body is found by distances alone (within ``tolerance``), with their observations."""
    identification = replace(config.identification, method="distances",
                             distance_tolerance=max(tolerance, config.identification.distance_tolerance))
    pipeline = FramePipeline(rig, [body], replace(config, identification=identification))
    found = []
    for frame in frames:
        observation = pipeline.process(frame.left, frame.right, frame.t).body(body.name)
        if observation is not None and observation.fit is not None:
            found.append((frame.t, observation))
    return found


@dataclass(frozen=True)
class Refinement:
    body: BodyModel  # the refined markers (in the file's frame) with their sigmas
    correction: np.ndarray  # (M, 3) refined minus the file's markers, metres
    correction_sigma: np.ndarray  # (M, 3)
    covariance: np.ndarray  # (3M, 3M) of the refined markers, rigid-motion directions removed
    rms_before: float  # px, reprojection RMS with the file's markers
    rms_after: float  # px, with the refined ones
    chi2_per_dof: float  # of the refined fit: 1 when the residuals are what the detections' sigmas say
    frames: int
    seen: np.ndarray  # (M,) frames in which each marker was measured


def _residuals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               measurement_factors: int) -> tuple[float, float, int]:
    """Of the first ``measurement_factors`` factors: the RMS of the raw (pixel) residuals, the sum of the
    squared whitened ones (chi-square, before any robust weight) and their number."""
    squares, chi2, count = 0.0, 0.0, 0
    for i in range(measurement_factors):
        factor: Any = graph.at(i)  # a NoiseModelFactor; GTSAM's stubs type it as its base
        error = np.asarray(factor.unwhitenedError(values))
        whitened = np.asarray(factor.whitenedError(values))
        squares += float(error @ error)
        chi2 += float(whitened @ whitened)
        count += len(error)
    return float(np.sqrt(squares / max(count, 1))), chi2, count


def rigid_motion_basis(points: np.ndarray) -> np.ndarray:
    """(3M, 6) the directions in which a rigid motion moves the (M, 3) points: translation, then rotation."""
    basis = np.zeros((3 * len(points), 6))
    for i, (x, y, z) in enumerate(points):
        basis[3 * i:3 * i + 3, :3] = np.eye(3)
        basis[3 * i:3 * i + 3, 3:] = [[0, z, -y], [-z, 0, x], [y, -x, 0]]  # -[p]x: d(R p) for a small rotation
    return basis


#: consecutive frames whose pose minima all lie further apart than this (radians), and than JUMP_SIGMAS of the
#: rotation's noise, are a jump, not motion
JUMP_RADIANS = 0.1
JUMP_SIGMAS = 5.0


@dataclass(frozen=True)
class PosePaths:
    """Each frame's pose minima, and the stretches of frames the body moved through continuously.

    Attributes:
        candidates: per frame, its minima (the best first: :func:`mmtrack.pose.fit_pose_candidates`).
        segments: (first, end) frame ranges between jumps.
    """

    candidates: list[list[PoseFit]]
    segments: list[tuple[int, int]]

    def path(self, starts: Sequence[int]) -> list[PoseFit]:
        """A pose per frame: in each segment, from minimum ``starts[s]`` of its first frame, the nearest
        minimum in rotation to the previous frame's."""
        out: list[PoseFit] = []
        for (first, end), start in zip(self.segments, starts, strict=True):
            out.append(self.candidates[first][min(start, len(self.candidates[first]) - 1)])
            for options in self.candidates[first + 1:end]:
                out.append(min(options, key=lambda f: rotation_angle(f.R, out[-1].R)))
        return out


def _rotation_variance(fit: PoseFit) -> float:
    """The fit's rotation variance (trace, rad^2), scaled up by its reduced chi-square where that exceeds 1."""
    return float(np.trace(fit.covariance[3:, 3:])) * max(1.0, fit.chi2 / max(fit.dof, 1))


def pose_paths(rig: StereoRig, observations: Sequence[tuple[float, BodyObservation]]) -> PosePaths:
    """The frames' pose minima and the take's continuous stretches (see :class:`PosePaths`).

    A flat body far away has two minima of its pose in every frame (its normal
    reflected about the line of sight), and which one a frame's fit lands in is
    close to a coin toss: a take whose frames mix them pulls the markers towards
    a shape that fits neither (0.4-0.55 mm at 3.5 m, against 0.06-0.09 mm from
    the right minimum in every frame). Between jumps the body moves little from
    frame to frame and the minima lie tenths of a radian apart, so a path that
    follows the nearest minimum stays in one. A body that is not flat has one
    minimum, and one path.
    """
    candidates = [fit_pose_candidates(rig, o.centres(rig), o.fitted.R, o.fitted.t) for _, o in observations]
    segments, first = [], 0
    for k in range(1, len(candidates)):
        # far away a frame's rotation scatters by tenths of a radian: a jump must stand out of that noise too
        noise = np.sqrt(sum(_rotation_variance(f) for f in (candidates[k - 1][0], candidates[k][0])))
        if min(rotation_angle(a.R, b.R) for a in candidates[k - 1] for b in candidates[k]) > max(
                JUMP_RADIANS, JUMP_SIGMAS * noise):
            segments.append((first, k))
            first = k
    segments.append((first, len(candidates)))
    return PosePaths(candidates, segments)


def refine_body(observations: Sequence[tuple[float, BodyObservation]], rig: StereoRig, body: BodyModel,
                config: TrackerConfig) -> Refinement:
    """Batch adjustment of the body's markers over the frames that show it (see the module's notes).

    Run along paths through the frames' pose minima (:func:`pose_paths`), and
    the adjustment with the smallest chi-square kept.
    """
    if len(observations) < MIN_FRAMES:
        raise MmtrackError(f"body '{body.name}' was found in {len(observations)} frames; at least {MIN_FRAMES} are "
                           "needed (is it in view, and the file within a centimetre of the truth?)")
    seen = np.zeros(len(body), dtype=int)
    for _, observation in observations:
        seen[observation.marker_index] += 1
    if np.any(seen == 0):
        missing = ", ".join(str(i) for i in np.flatnonzero(seen == 0))
        raise MmtrackError(f"body '{body.name}': marker(s) {missing} never measured; a refinement needs every marker")
    paths = pose_paths(rig, observations)

    def adjusted(starts: list[int]) -> Refinement | None:
        path = paths.path(starts)
        try:
            return _adjust([(t, replace(o, fit=fit)) for (t, o), fit in zip(observations, path, strict=True)], rig,
                           body, config, seen)
        except MmtrackError:  # a path through wrong minima may leave the system indeterminate
            return None

    # every segment from its first frame's best minimum, then each segment's other minimum tried in turn and
    # kept where the adjustment fits better: one adjustment per segment with two minima, not one per combination
    starts = [0] * len(paths.segments)
    best = adjusted(starts)
    for s, (first, _) in enumerate(paths.segments):
        if len(paths.candidates[first]) < 2:
            continue
        trial = adjusted(starts[:s] + [1] + starts[s + 1:])
        if trial is not None and (best is None or trial.chi2_per_dof < best.chi2_per_dof):
            best, starts[s] = trial, 1
    if best is None:
        return _adjust(observations, rig, body, config, seen)  # raises the reason, from the frames' own fits
    return best


def _adjust(observations: Sequence[tuple[float, BodyObservation]], rig: StereoRig, body: BodyModel,
            config: TrackerConfig, seen: np.ndarray) -> Refinement:
    """The batch adjustment from the observations' fitted poses."""
    factors = MeasurementFactors(rig, config.smoother)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, (_, observation) in enumerate(observations):
        fit = observation.fitted
        values.insert(X(k), contract_to_gtsam(se3(fit.R, fit.t), fit.covariance)[0])
        factors.add(graph, observation, X(k), L)
    measured = graph.size()
    for i, marker in enumerate(body.markers):
        values.insert(L(i), gtsam.Point3(marker))
    parameters = gtsam.LevenbergMarquardtParams()
    parameters.setMaxIterations(100)

    held = gtsam.NonlinearFactorGraph(graph)
    for i, marker in enumerate(body.markers):  # the file's markers, held
        held.add(gtsam.PriorFactorPoint3(L(i), gtsam.Point3(marker), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    before = gtsam.LevenbergMarquardtOptimizer(held, values, parameters).optimize()
    rms_before = _residuals(held, before, measured)[0]

    free = gtsam.NonlinearFactorGraph(graph)
    free.add(gtsam.PriorFactorPose3(X(0), before.atPose3(X(0)), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    # a frame whose detections the robust kernel all but discounts leaves its pose nearly free, and the
    # marginals then fail; a prior of 10 m / 10 rad on each pose holds it without telling the markers anything
    weak = gtsam.noiseModel.Isotropic.Sigma(6, 10.0)
    for k in range(1, len(observations)):
        free.add(gtsam.PriorFactorPose3(X(k), before.atPose3(X(k)), weak))
    after = gtsam.LevenbergMarquardtOptimizer(free, before, parameters).optimize()
    rms_after, chi2, residuals = _residuals(free, after, measured)
    # residuals larger than the detections' sigmas say (blur, calibration error, a wrong detection kept) make
    # the formal covariance too small by their ratio: scale it by the reduced chi-square, as a least-squares fit
    # of unknown noise level would
    dof = max(residuals - 6 * len(observations) - 3 * len(body) + 6, 1)
    scale = max(1.0, chi2 / dof)

    refined = np.array([after.atPoint3(L(i)) for i in range(len(body))])
    keys = gtsam.KeyVector([L(i) for i in range(len(body))])
    try:
        covariance = scale * gtsam.Marginals(free, after).jointMarginalCovariance(keys).fullMatrix()
    except RuntimeError:  # GTSAM's IndeterminateLinearSystemException
        raise MmtrackError(f"body '{body.name}': the markers are not determined by this recording (too few "
                           "frames with three or more markers in both cameras)") from None
    # onto the file's frame: the rigid motion that best fits the refined markers to the file's
    R, t = kabsch(refined, body.markers)
    refined = refined @ R.T + t
    rotation = np.kron(np.eye(len(body)), R)
    covariance = rotation @ covariance @ rotation.T
    basis = rigid_motion_basis(refined - refined.mean(axis=0))
    projector = np.eye(len(covariance)) - basis @ np.linalg.pinv(basis)
    covariance = projector @ covariance @ projector.T
    sigma = np.sqrt(np.clip(np.diag(covariance), 0.0, None)).reshape(-1, 3)
    depth = float(np.median([o.fitted.t[2] for _, o in observations]))
    written = np.hypot(sigma, systematic_sigma(depth, float(rig.left.K[0, 0])))
    return Refinement(replace(body, markers=refined, marker_sigma=written), refined - body.markers, written,
                      covariance, rms_before, rms_after, chi2 / dof, len(observations), seen)


@dataclass(frozen=True)
class MarkerCheck:
    marker: int
    seen_fraction: float  # of the frames that show the body
    correction: np.ndarray | None  # (3,) metres: where the recording puts it, minus the file
    sigma: np.ndarray | None  # (3,)
    verdict: str  # "ok", "moved", "missing"


def check_body(observations: Sequence[tuple[float, BodyObservation]], rig: StereoRig, body: BodyModel,
               config: TrackerConfig) -> list[MarkerCheck]:
    """Per marker: found how often, and how far from the file (see the module's notes)."""
    if len(observations) < MIN_FRAMES:
        raise MmtrackError(f"body '{body.name}' was found in {len(observations)} frames; at least {MIN_FRAMES} are "
                           "needed to check it")
    seen = np.zeros(len(body), dtype=int)
    for _, observation in observations:
        seen[observation.marker_index] += 1
    fraction = seen / len(observations)
    present = fraction >= MIN_SEEN_FRACTION
    refinement = None
    if present.sum() >= 3:
        kept = np.flatnonzero(present)
        sub = replace(body, markers=body.markers[kept], marker_sigma=None)
        remapped = []
        for stamp, observation in observations:
            keep = np.isin(observation.marker_index, kept)
            if keep.sum() >= 2:
                renumbered = np.searchsorted(kept, observation.marker_index[keep])
                remapped.append((stamp, _select_markers(observation, keep, renumbered, sub)))
        refinement = refine_body(remapped, rig, sub, config)
    kept = np.flatnonzero(present)
    if refinement is None:
        return [MarkerCheck(i, float(fraction[i]), None, None, "missing") for i in range(len(body))]
    shape, file_markers = refinement.body.markers, body.markers[kept]
    sigma = refinement.correction_sigma
    if body.marker_sigma is not None:  # the file's own uncertainty counts too
        sigma = np.hypot(sigma, body.marker_sigma[kept])
    limit = np.maximum(MOVED_FLOOR_M, MOVED_SIGMAS * np.linalg.norm(sigma, axis=1))
    # the recording's shape onto the file's frame by the markers that agree with it: one marker that moved
    # would pull a fit to all of them and seem to move them all, so the worst is left out while it is off
    inliers = list(range(len(kept)))
    while True:
        R, t = kabsch(shape[inliers], file_markers[inliers])
        correction = shape @ R.T + t - file_markers
        off = np.linalg.norm(correction, axis=1) / limit
        worst = max(inliers, key=lambda k: off[k])
        if off[worst] <= 1.0 or len(inliers) <= 3:
            break
        inliers.remove(worst)
    checks, index = [], {int(marker): k for k, marker in enumerate(kept)}
    for i in range(len(body)):
        k = index.get(i)
        if k is None:
            checks.append(MarkerCheck(i, float(fraction[i]), None, None, "missing"))
        else:
            checks.append(MarkerCheck(i, float(fraction[i]), correction[k], sigma[k],
                                      "moved" if off[k] > 1.0 else "ok"))
    return checks


def _select_markers(observation: BodyObservation, keep: np.ndarray, new_index: np.ndarray,
                    body: BodyModel) -> BodyObservation:
    """The observation restricted to some of its markers, renumbered for a body of just those."""
    obs = observation.observations
    selected = replace(obs, model=obs.model[keep], uv_left=obs.uv_left[keep], uv_right=obs.uv_right[keep],
                       sigma_left=obs.sigma_left[keep], sigma_right=obs.sigma_right[keep])
    return replace(observation, body=body, marker_index=new_index, observations=selected,
                   blob_left=observation.blob_left[keep], blob_right=observation.blob_right[keep],
                   shift_left=observation.shift_left[keep], shift_right=observation.shift_right[keep],
                   row_offset=observation.row_offset[keep])
