"""A seeded, randomized family of scenes: any rig, any body, the whole working range.

The paper's testbed is one rig (10 cm, rectified, mild distortion), one flat
plate of 30 mm discs and 0.9-2.2 m. A user brings their own; every draw here is
one such user:

* **rig**: 640x480 to 1280x800, focal 250-900 px (at most a 120 degree field),
  off-centre principal points, distortion k1 -0.35..+0.1 with k2 and tangential
  terms (monotonic over the whole image, as a real lens is), baseline 5-15 cm,
  toe-in and roll up to +-2 degrees;
* **bodies**: one or two, 3-6 markers, flat or raised (non-planar), discs or
  spheres of 10-40 mm, the body frame's origin up to 10 cm from the markers'
  centroid and its axes turned at random; every body is asymmetric (no two
  orderings of its markers share their distances within 1 cm) and the bodies
  of a scene are told apart at that margin too;
* **range**: from 0.4 m (or where the body still fits the image) out to where a
  marker is 3 px wide (or its disparity 4 px, or 8 m), with brightness falling as 1/Z^2
  from a camera exposed so that markers at the far end are dim (peak 10-20 read-noise
  sigmas, at least 18 grey levels); read noise 1-4, shot noise in half the scenes, background 0-30 with
  a gradient, optical blur 0.4-1.0 px, static glints in some scenes;
* **motion**: ``hold`` (three held poses, jumps between them) or ``smooth``
  (a robot's: up to 1 m/s and 1 rad/s with gentle accelerations; exposures
  up to 4 ms, so the markers blur).

:class:`GeneratedScene` offers what :func:`mmtrack.sim.record.render_frames`
needs, with the rig it was drawn with; :mod:`mmtrack.sim.cramer_rao` gives the
bound on each body's pose from the frames themselves.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from mmtrack.bodies import BodyModel, check_distinguishable
from mmtrack.errors import InputFileError
from mmtrack.geometry import se3, so3_exp
from mmtrack.match import MatcherConfig
from mmtrack.rig import Camera, StereoRig
from mmtrack.sim.nir import NirSettings
from mmtrack.sim.scene import Scene, SceneBody, SimMarker

IMAGE_SIZES = ((640, 480), (752, 480), (800, 600), (1024, 768), (1280, 720), (1280, 800))
MAX_FIELD_OF_VIEW = np.deg2rad(120.0)
FPS_CHOICES = (30.0, 50.0, 60.0, 90.0, 120.0)
#: two orderings of a body's markers (or two bodies) must differ by this much in some distance
ASYMMETRY = 0.010
#: the far end of the range: a marker this many pixels wide...
MIN_MARKER_PX = 3.0
#: ...or this disparity, whichever comes first
MIN_DISPARITY_PX = 4.0
MIN_DISTANCE = 0.4
#: markers stay this far inside the image (pixels beyond their radius)
IMAGE_MARGIN_PX = 4.0


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# --------------------------------------------------------------------------
# rigs
# --------------------------------------------------------------------------
def _corner_radius(K: np.ndarray, size: tuple[int, int]) -> float:
    """Largest normalised (distorted) radius over the image corners."""
    width, height = size
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], dtype=np.float64)
    xy = (corners - K[:2, 2]) / np.diag(K)[:2]
    return float(np.linalg.norm(xy, axis=1).max())


def _lens_is_sane(K: np.ndarray, D: np.ndarray, size: tuple[int, int]) -> bool:
    """Radial mapping monotonic out past the image corners, and undistortion converging there."""
    k1, k2, p1, p2, k3 = D
    r = np.linspace(0.0, 3.0, 3001)
    distorted = r * (1 + k1 * r**2 + k2 * r**4 + k3 * r**6)
    slope = np.diff(distorted)
    reach = _corner_radius(K, size) * 1.05
    rising = np.flatnonzero(slope <= 0)
    if len(rising) and distorted[rising[0]] <= reach:
        return False  # the lens folds back before the image corner
    if distorted[-1] < reach:
        return False
    camera = Camera(K, D)
    width, height = size
    grid = np.array([[u, v] for u in (0, width / 2, width - 1) for v in (0, height / 2, height - 1)], dtype=np.float64)
    back = camera.project(np.hstack([camera.normalize(grid), np.ones((len(grid), 1))]))
    return bool(np.abs(back - grid).max() < 1e-4)


def _random_lens(rng: np.random.Generator, size: tuple[int, int], focal: float) -> tuple[np.ndarray, np.ndarray]:
    width, height = size
    for _ in range(200):
        fx = focal * (1 + rng.normal(0, 0.01))
        fy = fx * (1 + rng.normal(0, 0.003))
        cx = (width - 1) / 2 + rng.uniform(-0.06, 0.06) * width
        cy = (height - 1) / 2 + rng.uniform(-0.06, 0.06) * height
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        k1 = rng.uniform(-0.35, 0.10)
        k2 = rng.uniform(0.2, 0.9) * k1**2 if k1 < 0 else rng.uniform(-0.02, 0.02)
        D = np.array([k1, k2, rng.uniform(-0.002, 0.002), rng.uniform(-0.002, 0.002), 0.0])
        if _lens_is_sane(K, D, size):
            return K, D
    raise RuntimeError("no sane lens drawn")  # pragma: no cover - 200 draws never all fail


def random_rig(rng: np.random.Generator) -> StereoRig:
    """A stereo pair from the ranges in the module docstring."""
    size = IMAGE_SIZES[rng.integers(len(IMAGE_SIZES))]
    min_focal = max(250.0, 0.5 * size[0] / np.tan(MAX_FIELD_OF_VIEW / 2))
    focal = rng.uniform(min_focal, max(900.0, min_focal + 50.0))
    K_left, D_left = _random_lens(rng, size, focal)
    while True:
        K_right, D_right = K_left.copy(), D_left.copy()
        K_right[0, 0] *= 1 + rng.normal(0, 0.015)
        K_right[1, 1] = K_right[0, 0] * (1 + rng.normal(0, 0.003))
        K_right[:2, 2] += rng.uniform(-8, 8, 2)
        D_right[:2] *= 1 + rng.normal(0, 0.08, 2)
        D_right[2:4] = rng.uniform(-0.002, 0.002, 2)
        if _lens_is_sane(K_right, D_right, size):
            break
    baseline = rng.uniform(0.05, 0.15)
    toe_in, roll, pitch = np.deg2rad(rng.uniform(-2, 2)), np.deg2rad(rng.uniform(-2, 2)), np.deg2rad(rng.normal(0, 0.3))
    R = so3_exp([pitch, toe_in, roll])
    right_centre = np.array([baseline, rng.normal(0, 0.002), rng.normal(0, 0.003)])
    return StereoRig(size, Camera(K_left, D_left), Camera(K_right, D_right), R, -R @ right_centre,
                     source="generated")


# --------------------------------------------------------------------------
# bodies
# --------------------------------------------------------------------------
def self_ambiguity(markers: np.ndarray) -> float:
    """The smallest, over every other ordering of the markers, of the largest change of a pairwise distance.

    Zero for a body with a symmetry (an isosceles triangle, a square): no
    distance-based identification can tell its markers apart.
    """
    distances = np.linalg.norm(markers[:, None] - markers[None], axis=2)
    n = len(markers)
    best = np.inf
    for order in itertools.permutations(range(n)):
        if order == tuple(range(n)):
            continue
        change = np.abs(distances[np.ix_(order, order)] - distances).max()
        best = min(best, float(change))
    return best


def random_body(rng: np.random.Generator, name: str, body_id: int,
                others: list[BodyModel] | None = None) -> BodyModel:
    """An asymmetric body of 3-6 markers, distinguishable from ``others`` by :data:`ASYMMETRY`."""
    others = others or []
    for _ in range(2000):
        count = int(rng.integers(3, 7))
        kind = "sphere" if rng.random() < 0.3 else "disc"
        diameter = rng.uniform(0.010, 0.040)
        separation = max(2.5 * diameter, 0.02)
        smallest = max(0.07, 1.6 * separation * np.sqrt(count))
        extent = rng.uniform(smallest, max(0.36, smallest + 0.05))
        layout = np.zeros((count, 3))
        layout[:, :2] = rng.uniform(-extent / 2, extent / 2, (count, 2))
        if rng.random() < 0.5:  # raised markers, on posts towards the cameras (-z)
            layout[:, 2] = -rng.uniform(0.0, 0.06, count)
            layout[rng.integers(count), 2] = 0.0
        centred = layout - layout.mean(axis=0)
        singular = np.linalg.svd(centred, compute_uv=False)
        if singular[1] < 0.25 * singular[0]:
            continue  # nearly collinear: a poorly conditioned pose
        gaps = np.linalg.norm(layout[:, None] - layout[None], axis=2) + np.eye(count)
        if gaps.min() < separation or self_ambiguity(layout) < ASYMMETRY:
            continue
        frame = _random_rotation(rng)
        origin = rng.normal(size=3)
        origin *= rng.uniform(0.02, 0.10) / np.linalg.norm(origin)
        markers = centred @ frame.T + origin
        body = BodyModel(name=name, id=body_id, markers=markers, marker_diameter=float(diameter), marker_type=kind,
                         normal=_triple(frame @ np.array([0.0, 0.0, -1.0])))
        try:
            check_distinguishable([*others, body], ASYMMETRY)
        except InputFileError:
            continue
        return body
    raise RuntimeError("no body drawn")  # pragma: no cover


# --------------------------------------------------------------------------
# poses
# --------------------------------------------------------------------------
def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    sine, cosine = float(np.linalg.norm(axis)), float(a @ b)
    if sine > 1e-9:
        return so3_exp(axis / sine * np.arctan2(sine, cosine))
    if cosine > 0:
        return np.eye(3)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    perpendicular = np.cross(a, helper)
    return so3_exp(perpendicular / np.linalg.norm(perpendicular) * np.pi)


def _facing_rotation(rng: np.random.Generator, body: BodyModel, sight: np.ndarray, max_tilt: float) -> np.ndarray:
    """A rotation turning the body's marker normal towards the camera, tilted by at most ``max_tilt``."""
    target = -sight / np.linalg.norm(sight)
    align = _rotation_between(np.asarray(body.normal), target)
    spin = so3_exp(target * rng.uniform(-np.pi, np.pi))
    tilt_axis = np.cross(target, rng.normal(size=3))
    tilt = so3_exp(tilt_axis / np.linalg.norm(tilt_axis) * rng.uniform(0, max_tilt))
    return tilt @ spin @ align


@dataclass(frozen=True)
class Visibility:
    """Which markers of a body an ideal pair of cameras sees at a pose."""

    left: np.ndarray  # (M,) bool
    right: np.ndarray

    @property
    def both(self) -> int:
        return int(np.sum(self.left & self.right))


#: two markers' images closer than their radii plus this merge into one blob
MERGE_GAP_PX = 3.0


def marker_visibility(rig: StereoRig, body: BodyModel, T: np.ndarray, margin_px: float = IMAGE_MARGIN_PX,
                      min_facing: float = 0.15,
                      others: list[tuple[np.ndarray, float]] | None = None) -> Visibility:
    """Markers inside each image (with their radius and a margin), facing it (discs) and not merged with another.

    ``others``: left-frame centres and radii of the scene's other markers, which
    a marker's image may merge with too.
    """
    R, t = T[:3, :3], T[:3, 3]
    centres = body.markers @ R.T + t
    normal = R @ np.asarray(body.normal)
    all_centres = np.vstack([centres] + [c for c, _ in others or []])
    all_radii = np.concatenate([np.full(len(centres), body.marker_diameter / 2)]
                               + [np.full(len(c), r) for c, r in others or []])
    out = []
    for camera, to_camera in ((rig.left, lambda p: p), (rig.right, rig.to_right_frame)):
        points = to_camera(all_centres)
        n = normal if camera is rig.left else rig.R @ normal
        uv = camera.project(points)
        radius_px = camera.focal * all_radii / np.maximum(points[:, 2], 1e-6)
        own = slice(0, len(centres))
        ahead = points[own, 2] > 0.05
        width, height = rig.image_size
        r_own, uv_own = radius_px[own], uv[own]
        inside = ((uv_own[:, 0] >= r_own + margin_px) & (uv_own[:, 0] <= width - 1 - r_own - margin_px)
                  & (uv_own[:, 1] >= r_own + margin_px) & (uv_own[:, 1] <= height - 1 - r_own - margin_px))
        if body.marker_type == "disc":
            facing = -(points[own] @ n) / np.linalg.norm(points[own], axis=1) >= min_facing
        else:
            facing = np.ones(len(centres), dtype=bool)
        gaps = np.linalg.norm(uv_own[:, None] - uv[None], axis=2) - r_own[:, None] - radius_px[None]
        gaps[np.arange(len(centres)), np.arange(len(centres))] = np.inf
        apart = gaps.min(axis=1) > MERGE_GAP_PX
        out.append(ahead & inside & facing & apart)
    return Visibility(*out)


def working_range(rig: StereoRig, body: BodyModel) -> tuple[float, float]:
    """(near, far): where the body still fits half the image, and where a marker is 3 px wide.

    Or where the disparity falls to 4 px, or the matcher's default working range ends (8 m: beyond it
    two markers on one row could pair crosswise), whichever comes first.
    """
    focal = min(rig.left.focal, rig.right.focal)
    span = 2 * np.linalg.norm(body.markers - body.markers.mean(axis=0), axis=1).max() + body.marker_diameter
    near = max(MIN_DISTANCE, focal * span / (0.5 * min(rig.image_size)))
    far = min(focal * body.marker_diameter / MIN_MARKER_PX, focal * rig.baseline / MIN_DISPARITY_PX,
              MatcherConfig().max_depth)
    return near, far


def _place(rng: np.random.Generator, rig: StereoRig, body: BodyModel, distance: float, max_tilt: float,
           region: tuple[float, float, float, float] = (0.2, 0.8, 0.2, 0.8)) -> np.ndarray | None:
    """T_left_body with the markers' centroid at ``distance`` inside an image region, every marker seen."""
    width, height = rig.image_size
    for _ in range(60):
        uv = np.array([[rng.uniform(region[0], region[1]) * width, rng.uniform(region[2], region[3]) * height]])
        ray = np.append(rig.left.normalize(uv)[0], 1.0)
        centre = ray * distance
        R = _facing_rotation(rng, body, centre, max_tilt)
        T = se3(R, centre - R @ body.markers.mean(axis=0))
        seen = marker_visibility(rig, body, T, margin_px=IMAGE_MARGIN_PX + 6)
        if seen.both == len(body):
            return T
    return None


# --------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------
@dataclass
class GeneratedScene:
    """One generated sequence: rig, bodies, their motion and the cameras' settings.

    Offers what :func:`mmtrack.sim.record.render_frames` needs (``scene()``,
    ``body_pose``, ``nir_settings()``, ``times``, ``frames``, ``bodies``).
    """

    name: str
    description: str
    seed: int
    rig: StereoRig
    bodies: list[BodyModel]
    poses: dict[str, Callable[[float], np.ndarray]]
    settings: NirSettings
    fps: float
    frames: int
    kind: str  # "hold" or "smooth"
    glints: list[SimMarker] = field(default_factory=list)
    #: frame index -> True at the first frame of each new held pose
    jumps: set[int] = field(default_factory=set)
    parameters: dict[str, float] = field(default_factory=dict)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.frames) / self.fps

    def body_pose(self, name: str, t: float) -> np.ndarray:
        return self.poses[name](t)

    def nir_settings(self) -> NirSettings:
        return self.settings

    def scene_bodies(self, poses: dict[str, Callable[[float], np.ndarray]] | None = None) -> list[SceneBody]:
        poses = poses or self.poses
        out = []
        for body in self.bodies:
            markers = [SimMarker(_triple(m), body.marker_diameter / 2, kind=body.marker_type, normal=body.normal,
                                 reflectivity=float(self.parameters.get(f"reflectivity_{body.name}_{i}", 1.0)))
                       for i, m in enumerate(body.markers)]
            out.append(SceneBody(body.name, markers, poses[body.name]))
        return out

    def scene(self) -> Scene:
        bodies = self.scene_bodies()
        if self.glints:
            bodies.append(SceneBody("glints", self.glints, lambda t: np.eye(4)))
        return Scene(bodies)

    def visibility(self, name: str, t: float) -> Visibility:
        """Which of a body's markers are seen (in view, facing, not merged with any other marker or glint)."""
        body = next(b for b in self.bodies if b.name == name)
        others = []
        for other in self.bodies:
            if other.name != name:
                T = self.poses[other.name](t)
                others.append((other.markers @ T[:3, :3].T + T[:3, 3], other.marker_diameter / 2))
        for glint in self.glints:
            others.append((np.array([glint.centre]), glint.radius))
        return marker_visibility(self.rig, body, self.poses[name](t), others=others)


def _hold_motion(rng: np.random.Generator, rig: StereoRig, bodies: list[BodyModel], ranges: list[tuple[float, float]],
                 frames: int, fps: float, holds: int = 3) -> tuple[dict[str, Callable], set[int]]:
    """Piecewise-constant poses: ``holds`` held poses per body, jumps between frames."""
    length = frames // holds
    starts = [k * length for k in range(holds)]
    poses = {}
    regions = _regions(len(bodies))
    for body, (near, far), region in zip(bodies, ranges, regions, strict=True):
        held = []
        for _ in range(holds):
            T = None
            while T is None:
                T = _place(rng, rig, body, float(np.exp(rng.uniform(np.log(near), np.log(far)))),
                           _max_tilt(body), region)
            held.append(T)
        boundaries = np.array(starts[1:]) - 0.5  # jumps half-way between frames

        def pose_at(t: float, held=held, boundaries=boundaries) -> np.ndarray:
            return held[int(np.searchsorted(boundaries, t * fps))]

        poses[body.name] = pose_at
    return poses, set(starts[1:])


def _max_tilt(body: BodyModel) -> float:
    return np.deg2rad(50.0 if body.marker_type == "disc" else 60.0)


def _regions(count: int) -> list[tuple[float, float, float, float]]:
    """Image regions for the bodies' centroids: the middle for one, the two halves for two."""
    if count == 1:
        return [(0.25, 0.75, 0.25, 0.75)]
    return [(0.2, 0.4, 0.25, 0.75), (0.6, 0.8, 0.25, 0.75)]


def _smooth_motion(rng: np.random.Generator, rig: StereoRig, bodies: list[BodyModel],
                   ranges: list[tuple[float, float]], frames: int, fps: float) -> dict[str, Callable]:
    """A robot's smooth motion: constant linear and angular velocity, plus gentle sinusoids, kept in view.

    Speeds up to 1 m/s and 1 rad/s (what blurs a long exposure), accelerations
    of the sinusoids up to 0.5 m/s^2 and 1 rad/s^2, centred on a random nominal
    pose at mid-sequence.
    """
    duration = frames / fps
    poses = {}
    regions = _regions(len(bodies))
    for body, (near, far), region in zip(bodies, ranges, regions, strict=True):
        for _attempt in range(100):
            distance = float(np.exp(rng.uniform(np.log(near), np.log(far))))
            base = None
            while base is None:
                base = _place(rng, rig, body, distance, 0.6 * _max_tilt(body), region)
            field_m = distance * min(rig.image_size) / (2 * rig.left.focal)  # half the view's width at the body
            direction = rng.normal(size=3) * np.array([1.0, 1.0, 0.4])
            velocity = direction / np.linalg.norm(direction) * min(rng.uniform(0.1, 1.0), 0.5 * field_m / duration)
            axis = rng.normal(size=3)
            spin = axis / np.linalg.norm(axis) * min(rng.uniform(0.1, 1.0), 0.3 / duration)
            frequency = rng.uniform(0.3, 1.5, 3)
            amplitude = rng.uniform(0.05, 0.5, 3) / (2 * np.pi * frequency) ** 2
            phase = rng.uniform(0, 2 * np.pi, 3)
            spin_frequency = rng.uniform(0.3, 1.5, 3)
            spin_amplitude = np.minimum(rng.uniform(0.1, 1.0, 3) / (2 * np.pi * spin_frequency) ** 2, 0.2)
            spin_phase = rng.uniform(0, 2 * np.pi, 3)
            R0, t0 = base[:3, :3], base[:3, 3]
            centroid = R0 @ body.markers.mean(axis=0) + t0

            def pose_at(t: float, R0=R0, centroid=centroid, v=velocity, w=spin, a=amplitude, f=frequency, p=phase,
                        b=spin_amplitude, g=spin_frequency, q=spin_phase, body=body) -> np.ndarray:
                s = t - duration / 2
                offset = v * s + a * (np.sin(2 * np.pi * f * t + p) - np.sin(p))
                rotvec = w * s + b * (np.sin(2 * np.pi * g * t + q) - np.sin(q))
                R = so3_exp(rotvec) @ R0
                return se3(R, centroid + offset - R @ body.markers.mean(axis=0))

            samples = np.linspace(0, duration, 25)
            if all(marker_visibility(rig, body, pose_at(float(t))).both == len(body) for t in samples):
                poses[body.name] = pose_at
                break
        else:  # pragma: no cover - 100 attempts always find a path in view
            raise RuntimeError("no smooth path in view")
    return poses


def generate_scene(seed: int, frames: int = 30, kind: str | None = None, bodies: int | None = None) -> GeneratedScene:
    """The scene of one seed: rig, bodies, range, motion, camera settings (see the module docstring)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 9001]))
    rig = random_rig(rng)
    count = bodies if bodies is not None else (2 if rng.random() < 0.3 else 1)
    models: list[BodyModel] = []
    ranges: list[tuple[float, float]] = []
    while len(models) < count:
        body = random_body(rng, f"body{len(models) + 1}", len(models) + 1, models)
        near, far = working_range(rig, body)
        if near < 0.85 * far:
            models.append(body)
            ranges.append((near, far))
    if count == 2:  # side by side at one depth range: the overlap of the two
        common = (max(r[0] for r in ranges), min(r[1] for r in ranges))
        if common[0] >= 0.85 * common[1]:
            return generate_scene(seed + 100_000, frames, kind, bodies)
        ranges = [common, common]
    kind = kind or ("hold" if rng.random() < 0.5 else "smooth")
    fps = float(FPS_CHOICES[rng.integers(len(FPS_CHOICES))])
    jumps: set[int] = set()
    if kind == "hold":
        poses, jumps = _hold_motion(rng, rig, models, ranges, frames, fps)
    else:
        poses = _smooth_motion(rng, rig, models, ranges, frames, fps)
    far = max(r[1] for r in ranges)
    noise_sigma = float(rng.uniform(1.0, 4.0))
    optical_blur = float(rng.uniform(0.4, 1.0))
    # The camera is exposed so that the dimmest marker at the far end of the range peaks 10-20 read-noise sigmas
    # above the background (what a detector needs to find it at all, and the region of interest):
    # a disc of radius R px through a Gaussian of sigma s peaks at 1 - exp(-R^2 / 2 s^2) of its brightness,
    # and turned by up to 50 degrees at reflectivity 0.8 it returns ~0.5 of a head-on one's light.
    far_peak = max(18.0, noise_sigma * rng.uniform(10.0, 20.0))
    smallest = min(min(rig.left.focal, rig.right.focal) * b.marker_diameter / 2 / far for b in models)
    peak_share = 1.0 - np.exp(-(smallest**2) / (2 * (optical_blur**2 + 1.0 / 12.0)))
    settings = NirSettings(
        exposure=500e-6 if kind == "hold" else float(rng.uniform(0.5e-3, 4e-3)),
        gain=float(far_peak * far**2 / (0.5 * peak_share)),
        background=float(rng.uniform(0.0, 30.0)),
        noise_sigma=noise_sigma,
        shot_noise=float(rng.uniform(0.1, 0.5)) if rng.random() < 0.5 else 0.0,
        background_slope=(float(rng.normal(0, 0.003)), float(rng.normal(0, 0.003))),
        optical_blur_px=optical_blur,
        supersample=4,
    )
    parameters = {"far_peak": far_peak, "far": far}
    for body in models:
        for i in range(len(body)):
            parameters[f"reflectivity_{body.name}_{i}"] = float(rng.uniform(0.8, 1.0))
    glints = []
    if rng.random() < 0.3:
        reference = poses[models[0].name](0.0)
        centre = reference[:3, :3] @ models[0].markers.mean(axis=0) + reference[:3, 3]
        for _ in range(int(rng.integers(1, 4))):
            spot = centre + rng.uniform(-0.3, 0.3, 3) * np.array([1.0, 1.0, 0.5]) * centre[2]
            glints.append(SimMarker(tuple(spot), 0.0015, kind="sphere", reflectivity=float(rng.uniform(2.0, 6.0))))
    description = (f"{kind}, {len(models)} bod{'y' if len(models) == 1 else 'ies'} "
                   f"({', '.join(f'{len(b)} {b.marker_type}s of {1e3 * b.marker_diameter:.0f} mm' for b in models)}), "
                   f"{ranges[0][0]:.2f}-{ranges[0][1]:.2f} m, rig {rig.image_size[0]}x{rig.image_size[1]} "
                   f"f {rig.left.focal:.0f} px b {100 * rig.baseline:.1f} cm k1 {rig.left.D[0]:+.2f}, {fps:.0f} fps")
    return GeneratedScene(name=f"gen-{seed:04d}", description=description, seed=seed, rig=rig, bodies=models,
                          poses=poses, settings=settings, fps=fps, frames=frames, kind=kind, glints=glints,
                          jumps=jumps, parameters=parameters)


def generate_scenes(count: int, frames: int = 30, first_seed: int = 0) -> Iterator[GeneratedScene]:
    for seed in range(first_seed, first_seed + count):
        yield generate_scene(seed, frames)
