"""A physically honest renderer of what the rig's cameras see.

Near-infrared frames (``NirRenderer``): retroreflective discs and spheres lit by
LEDs beside each lens, on a dark background.

* **Geometry is exact per sub-sample.** Every pixel is split into S x S
  sub-samples at OpenCV's convention (pixel (0, 0)'s centre at (0, 0), so a
  pixel covers [u - 1/2, u + 1/2]). Each sub-sample's ray through the camera's
  own distortion is intersected with the disc's plane and tested against the
  disc's radius (a sphere: the ray's distance to the centre). No ellipse is
  drawn. Rays come from a per-camera table at pixel nodes, computed once with a
  converged inverse distortion and interpolated bilinearly between nodes
  (``cv2.resize``, whose pixel-centre convention lands exactly on the
  sub-sample grid); the interpolation error is ~1e-5 px for these lenses.
* **Radiometry.** A retroreflector returns the LED light to the lens: irradiance
  falls as 1/Z^2 and the sheeting's return falls with the entrance angle as
  cos(theta)^p. The sensor integrates over the exposure, the optics blur
  (Gaussian PSF, on the sub-sample grid: before the pixels integrate), the
  sensor adds read noise (and shot noise, if set), saturates at 255 and
  quantises. Sub-samples cover the marker's edge by their distance to it (a box
  filter of the edge), so a noise-free centroid is the disc's to ~1e-3 px.
* **Motion blur.** Coverage is averaged over poses sampled uniformly across the
  exposure; the truth is the pose at mid-exposure.
* **Distractors** the paper names: bright small glints (screw heads; modelled as
  small specular spheres in the scene), large sun-like blobs, visible-light
  sources that look green in colour frames, a blob only one camera sees, and
  occlusion of chosen markers over chosen frames.

RGB frames (``RgbRenderer``): the paper's plate, white with a tag36h11
AprilTag, seen by the RGB camera between the IR pair with its longer exposure.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from mmtrack.rig import Camera, StereoRig

Pose = np.ndarray  # (4, 4) homogeneous transform


@dataclass(frozen=True)
class SimMarker:
    """A retroreflector (or a glint) on a simulated body, in the body frame."""

    centre: tuple[float, float, float]
    radius: float
    kind: str = "disc"  # "disc" or "sphere"
    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)  # outward, towards the cameras
    reflectivity: float = 1.0


@dataclass
class SceneBody:
    """A rigid set of markers moving as ``pose_at(t)`` = T_left_body (4x4)."""

    name: str
    markers: Sequence[SimMarker]
    pose_at: Callable[[float], Pose]
    #: marker indices hidden at a frame: ``hidden(frame_index) -> set``
    hidden: Callable[[int], set[int]] = field(default=lambda frame: set())


@dataclass(frozen=True)
class ImageBlob:
    """A light source that is no marker: a Gaussian blob at a fixed pixel position."""

    uv: tuple[float, float]
    sigma_px: float
    peak: float
    camera: str = "both"  # "left", "right" or "both"
    green: bool = False  # a visible-light source: green-dominant in colour frames


@dataclass
class Scene:
    bodies: list[SceneBody]
    blobs: list[ImageBlob] = field(default_factory=list)


@dataclass(frozen=True)
class NirSettings:
    """Camera and radiometry settings of the NIR cameras.

    ``gain`` is the grey level a head-on marker would reach at 1 m before
    saturation; with the default a marker saturates up to ~1.2 m and peaks near
    80 at 2.23 m, as dim far markers do on the paper's ArduCams.
    """

    exposure: float = 500e-6
    supersample: int = 6  # 36 rays a pixel: disc centroids exact to ~0.01 px
    gain: float = 400.0
    angle_exponent: float = 1.0
    background: float = 6.0
    noise_sigma: float = 3.0  # read noise, grey levels
    #: shot noise: variance added per grey level of light (1 / the sensor's electrons per grey level); 0: none
    shot_noise: float = 0.0
    #: background slope in grey levels per pixel along u and v, about the image centre (vignetting, ambient light)
    background_slope: tuple[float, float] = (0.0, 0.0)
    optical_blur_px: float = 0.6
    saturation: float = 255.0
    colour: bool = False
    max_time_samples: int = 24
    blur_step_px: float = 0.25  # one exposure sample per this much image motion


# --------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------
def transform(pose: Pose, points: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ pose[:3, :3].T + pose[:3, 3]


def _node_rays(camera: Camera, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Converged normalised rays at a grid of pixel nodes, (len(vs), len(us), 2).

    Undistorting a million nodes one by one costs seconds on a strong lens;
    rays vary smoothly, so they are undistorted on a coarse grid, interpolated
    (cubic) between, and that guess is converged by the camera's own Newton steps.
    """
    grid = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    if len(us) < 16 or len(vs) < 16:
        return camera.normalize(grid).reshape(len(vs), len(us), 2)
    from scipy.interpolate import RectBivariateSpline

    coarse_u = np.unique(np.append(us[::8], us[-1]))
    coarse_v = np.unique(np.append(vs[::8], vs[-1]))
    coarse = np.stack(np.meshgrid(coarse_u, coarse_v), axis=-1).reshape(-1, 2)
    rays = camera.normalize(coarse).reshape(len(coarse_v), len(coarse_u), 2)
    guess = np.stack([RectBivariateSpline(coarse_v, coarse_u, rays[..., k])(vs, us) for k in range(2)], axis=-1)
    return camera.normalize(grid, initial=guess.reshape(-1, 2)).reshape(len(vs), len(us), 2)


_RAY_TABLES: dict[tuple, RayTable] = {}


def ray_table(camera: Camera, image_size: tuple[int, int]) -> RayTable:
    """The camera's :class:`RayTable`, computed once per process."""
    key = (camera.K.tobytes(), camera.D.tobytes(), tuple(image_size))
    if key not in _RAY_TABLES:
        _RAY_TABLES[key] = RayTable(camera, image_size)
    return _RAY_TABLES[key]


class RayTable:
    """Normalised rays (x/z, y/z) of one camera at every pixel node, with a margin."""

    MARGIN = 2

    def __init__(self, camera: Camera, image_size: tuple[int, int]) -> None:
        width, height = image_size
        m = self.MARGIN
        rays = _node_rays(camera, np.arange(-m, width + m, dtype=np.float64),
                          np.arange(-m, height + m, dtype=np.float64))
        self.table = rays.astype(np.float32)
        self.camera = camera
        self.size = image_size

    def subsample_rays(self, u0: int, v0: int, width: int, height: int, s: int) -> np.ndarray:
        """Rays at the S x S sub-sample centres of pixels [u0, u0+width) x [v0, v0+height).

        Sub-sample i of pixel u sits at ``u - 1/2 + (i + 1/2)/S``; ``cv2.resize``
        by S samples source node ``(x + 1/2)/S - 1/2``, the same point, so resizing
        a node patch that starts one node early and cropping S samples is exact
        bilinear interpolation with no edge clamping.
        """
        m = self.MARGIN
        patch = self.table[v0 + m - 1 : v0 + m + height + 1, u0 + m - 1 : u0 + m + width + 1]
        fine = cv2.resize(patch, ((width + 2) * s, (height + 2) * s), interpolation=cv2.INTER_LINEAR)
        return fine[s : s + height * s, s : s + width * s]


def _soft_coverage(distance: np.ndarray) -> np.ndarray:
    """Coverage of each sub-sample from a signed distance to the marker's edge (negative inside).

    The distance is turned into sub-sample units by its own gradient across the
    sub-sample grid, and the coverage ramps linearly over one sub-sample: a box
    filter of the edge, which is exact for a straight edge. With a hard inside/out
    test a disc's image centroid carries the sub-sample grid's rounding, ~0.01 px
    at 6x6 rays a pixel, as large as the noise-limited precision of a dim blob.
    """
    grad_v, grad_u = np.gradient(distance)
    step = np.sqrt(grad_u * grad_u + grad_v * grad_v)
    with np.errstate(divide="ignore", invalid="ignore"):
        scaled = np.where(step > 0, distance / step, np.where(distance < 0, -1.0, 1.0))
    return np.clip(0.5 - scaled, 0.0, 1.0)


def _coverage_disc(rays: np.ndarray, centre: np.ndarray, normal: np.ndarray, radius: float) -> np.ndarray:
    x, y = rays[..., 0], rays[..., 1]
    n_dot_d = normal[0] * x + normal[1] * y + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = float(normal @ centre) / n_dot_d
    # where the ray meets the disc's plane, s d with d = (x, y, 1): its distance from the centre, minus r
    dx = s * x - centre[0]
    dy = s * y - centre[1]
    dz = s - centre[2]
    distance = np.sqrt(dx * dx + dy * dy + dz * dz) - radius
    distance = np.where((s > 0) & np.isfinite(distance), distance, 10.0 * radius)
    return _soft_coverage(distance)


def _coverage_sphere(rays: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    x, y = rays[..., 0], rays[..., 1]
    d_dot_c = x * centre[0] + y * centre[1] + centre[2]
    d_dot_d = x * x + y * y + 1.0
    # distance of the centre from the ray, minus r: |c|^2 - (d.c)^2 / |d|^2 is its square
    distance = np.sqrt(np.maximum(float(centre @ centre) - d_dot_c * d_dot_c / d_dot_d, 0.0)) - radius
    return _soft_coverage(np.where(d_dot_c > 0, distance, 10.0 * radius))


def exposure_times(t_mid: float, exposure: float, samples: int) -> np.ndarray:
    """Sample times spread uniformly across an exposure centred on ``t_mid``."""
    return t_mid + exposure * ((np.arange(samples) + 0.5) / samples - 0.5)


@dataclass(frozen=True)
class _MarkerState:
    centres: np.ndarray  # (N_t, 3) in the camera frame at each exposure sample
    normals: np.ndarray  # (N_t, 3)
    marker: SimMarker


class NirRenderer:
    """Renders the NIR stereo pair of a :class:`Scene` at a mid-exposure time."""

    def __init__(self, rig: StereoRig, settings: NirSettings | None = None, seed: int = 0) -> None:
        self.rig = rig
        self.settings = settings or NirSettings()
        self.seed = int(seed)

    @cached_property
    def _rays(self) -> tuple[RayTable, RayTable]:
        return ray_table(self.rig.left, self.rig.image_size), ray_table(self.rig.right, self.rig.image_size)

    # -- motion sampling ----------------------------------------------------
    def _sample_count(self, scene: Scene, t: float) -> int:
        st = self.settings
        if st.exposure <= 0:
            return 1
        start, end = t - st.exposure / 2, t + st.exposure / 2
        motion = 0.0
        for body in scene.bodies:
            points = np.array([m.centre for m in body.markers])
            uv0 = self.rig.left.project(transform(body.pose_at(start), points))
            uv1 = self.rig.left.project(transform(body.pose_at(end), points))
            motion = max(motion, float(np.max(np.linalg.norm(uv1 - uv0, axis=1))))
        return int(np.clip(np.ceil(motion / st.blur_step_px), 1, st.max_time_samples))

    def _marker_states(self, scene: Scene, t: float, frame: int) -> list[_MarkerState]:
        times = exposure_times(t, self.settings.exposure, self._sample_count(scene, t))
        states = []
        for body in scene.bodies:
            poses = [body.pose_at(float(tk)) for tk in times]
            hidden = body.hidden(frame)
            for index, marker in enumerate(body.markers):
                if index in hidden:
                    continue
                centres = np.array([transform(p, np.asarray(marker.centre)) for p in poses])
                normals = np.array([p[:3, :3] @ np.asarray(marker.normal) for p in poses])
                states.append(_MarkerState(centres, normals, marker))
        return states

    # -- one camera -----------------------------------------------------------
    def _irradiance(self, rays: RayTable, states: list[_MarkerState], to_camera: Pose) -> np.ndarray:
        """Noise-free, unsaturated, blurred marker signal of one camera (float32)."""
        st = self.settings
        width, height = self.rig.image_size
        image = np.zeros((height, width), np.float32)
        s = st.supersample
        pad = int(np.ceil(3 * st.optical_blur_px)) + 2
        for state in states:
            centres = transform(to_camera, state.centres)
            normals = state.normals @ to_camera[:3, :3].T
            if np.any(centres[:, 2] <= 0.01):
                continue
            marker = state.marker
            if marker.kind == "disc":
                facing = -np.einsum("ij,ij->i", normals, centres) / np.linalg.norm(centres, axis=1)
                if np.all(facing <= 0):
                    continue
                cos_theta = np.clip(facing, 0.0, 1.0)
            else:
                cos_theta = np.ones(len(centres))
            brightness = st.gain * marker.reflectivity * cos_theta**st.angle_exponent / centres[:, 2] ** 2
            # bounding box over the exposure: the rim projected at both ends, padded
            rim = centres[[0, -1], None, :] + marker.radius * np.array(
                [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
            )
            uv = rays.camera.project(rim.reshape(-1, 3))
            u0 = int(np.floor(uv[:, 0].min())) - pad
            v0 = int(np.floor(uv[:, 1].min())) - pad
            u1 = int(np.ceil(uv[:, 0].max())) + pad + 1
            v1 = int(np.ceil(uv[:, 1].max())) + pad + 1
            u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
            if u1 <= u0 or v1 <= v0:
                continue
            ray_patch = rays.subsample_rays(u0, v0, u1 - u0, v1 - v0, s)
            signal = np.zeros(ray_patch.shape[:2], np.float32)
            for k in range(len(centres)):
                if brightness[k] <= 0:
                    continue
                if marker.kind == "disc":
                    inside = _coverage_disc(ray_patch, centres[k], normals[k], marker.radius)
                else:
                    inside = _coverage_sphere(ray_patch, centres[k], marker.radius)
                signal += np.float32(brightness[k] / len(centres)) * inside
            if st.optical_blur_px > 0:
                # the optics blur the light before the pixels integrate it: blurring pixel values instead
                # would keep the pixel grid's sampling error in every centroid ("pixel locking", 0.01 px)
                signal = np.asarray(cv2.GaussianBlur(signal, (0, 0), st.optical_blur_px * s,
                                                     borderType=cv2.BORDER_CONSTANT), dtype=np.float32)
            image[v0:v1, u0:u1] += signal.reshape(v1 - v0, s, u1 - u0, s).mean(axis=(1, 3))
        return image

    def _blob_layers(self, scene: Scene, side: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(white, green) layers of the non-marker light sources for one camera."""
        blobs = [b for b in scene.blobs if b.camera in (side, "both")]
        if not blobs:
            return None
        width, height = self.rig.image_size
        white = np.zeros((height, width), np.float32)
        green = np.zeros((height, width), np.float32)
        for blob in blobs:
            reach = int(np.ceil(4 * blob.sigma_px))
            cu, cv = blob.uv
            u0, u1 = max(int(cu) - reach, 0), min(int(cu) + reach + 1, width)
            v0, v1 = max(int(cv) - reach, 0), min(int(cv) + reach + 1, height)
            if u1 <= u0 or v1 <= v0:
                continue
            uu, vv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
            spot = blob.peak * np.exp(-((uu - cu) ** 2 + (vv - cv) ** 2) / (2 * blob.sigma_px**2))
            (green if blob.green else white)[v0:v1, u0:u1] += spot.astype(np.float32)
        return white, green

    def _expose(self, signal: np.ndarray, layers: tuple[np.ndarray, np.ndarray] | None, rng_seed: int) -> np.ndarray:
        """Add background, noise; saturate and quantise (grey or BGR)."""
        st = self.settings
        rng = np.random.default_rng(rng_seed)
        channels = 3 if st.colour else 1
        out = []
        background = self.background_level()
        for channel in range(channels):
            plane = signal + background
            if layers is not None:
                white, green = layers
                # Visible light passes the (removed-filter) Bayer's green most: green-dominant in
                # colour; a grey camera sums the channels as luma does.
                green_weight = (0.3, 1.0, 0.3)[channel] if st.colour else 0.5
                plane = plane + white + np.float32(green_weight) * green
            if st.shot_noise > 0:
                sigma = np.sqrt(np.float32(st.noise_sigma**2) + np.float32(st.shot_noise) * np.maximum(plane, 0.0))
                plane = plane + sigma * rng.standard_normal(plane.shape, dtype=np.float32)
            elif st.noise_sigma > 0:
                plane = plane + np.float32(st.noise_sigma) * rng.standard_normal(plane.shape, dtype=np.float32)
            np.clip(plane + np.float32(0.5), 0, st.saturation, out=plane)
            out.append(plane.astype(np.uint8))
        return out[0] if channels == 1 else np.dstack(out)

    def background_level(self) -> np.ndarray | np.float32:
        """The background level: a constant, or a plane through it at the image centre."""
        st = self.settings
        if st.background_slope == (0.0, 0.0):
            return np.float32(st.background)
        width, height = self.rig.image_size
        u = (np.arange(width, dtype=np.float32) - (width - 1) / 2) * np.float32(st.background_slope[0])
        v = (np.arange(height, dtype=np.float32) - (height - 1) / 2) * np.float32(st.background_slope[1])
        return np.float32(st.background) + u[None, :] + v[:, None]

    def render_signal(self, scene: Scene, t: float, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The noise-free, unsaturated float signal of both cameras (for tests and truth)."""
        states = self._marker_states(scene, t, frame)
        to_right = np.eye(4)
        to_right[:3, :3], to_right[:3, 3] = self.rig.R, self.rig.T
        rays_left, rays_right = self._rays
        return self._irradiance(rays_left, states, np.eye(4)), self._irradiance(rays_right, states, to_right)

    def render(self, scene: Scene, t: float, frame: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Left and right uint8 images (BGR when ``settings.colour``), deterministic in (seed, frame)."""
        left, right = self.render_signal(scene, t, frame)
        seeds = np.random.SeedSequence([self.seed, frame]).generate_state(2)
        return (
            self._expose(left, self._blob_layers(scene, "left"), int(seeds[0])),
            self._expose(right, self._blob_layers(scene, "right"), int(seeds[1])),
        )


# --------------------------------------------------------------------------
# RGB camera with the AprilTag plate
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class RgbSettings:
    exposure: float = 15e-3  # an auto-exposed RGB camera indoors: far longer than the IR 500 us
    supersample: int = 6  # 36 rays a pixel: a tag's edges fall within 1/12 px (3 left +-1 % of scale per pose)
    time_samples_max: int = 16
    blur_step_px: float = 0.5
    noise_sigma: float = 2.0
    optical_blur_px: float = 0.7
    plate_grey: float = 210.0
    background_grey: float = 60.0
    tag_dark: float = 25.0


@dataclass(frozen=True)
class TagPlate:
    """The paper's plate as the RGB camera sees it: white, a tag in the centre.

    Body frame: origin at the tag centre, x right, y down, z into the plate (the
    AprilTag convention), so the plate lies in z = 0.
    """

    tag_size: float = 0.052  # outer edge of the black border, metres
    tag_id: int = 0
    plate_width: float = 0.24
    plate_height: float = 0.24
    disc_centres: tuple[tuple[float, float], ...] = ()
    disc_radius: float = 0.015


class RgbRenderer:
    """Renders the RGB camera's view of a :class:`TagPlate` (3-channel BGR, grey content)."""

    TEXTURE_PX_PER_M = 4000.0  # 0.25 mm texels: finer than a pixel at the closest trial

    def __init__(self, camera: Camera, image_size: tuple[int, int], plate: TagPlate,
                 settings: RgbSettings | None = None, seed: int = 0) -> None:
        self.camera = camera
        self.size = image_size
        self.plate = plate
        self.settings = settings or RgbSettings()
        self.seed = int(seed)
        self.texture = self._make_texture()

    def _make_texture(self) -> np.ndarray:
        st, plate, ppm = self.settings, self.plate, self.TEXTURE_PX_PER_M
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        cells = 8  # 6x6 data bits inside a one-cell black border
        cell_px = int(round(plate.tag_size * ppm / cells))
        marker = cv2.aruco.generateImageMarker(dictionary, plate.tag_id, cells * cell_px, borderBits=1)
        tag = np.where(marker > 127, st.plate_grey, st.tag_dark).astype(np.float32)
        side = tag.shape[0]
        # same parity as the tag, so the tag sits exactly in the middle of the plate
        width = side + 2 * int(round((plate.plate_width * ppm - side) / 2))
        height = side + 2 * int(round((plate.plate_height * ppm - side) / 2))
        texture = np.full((height, width), st.plate_grey, np.float32)
        top, left = (height - side) // 2, (width - side) // 2
        texture[top : top + side, left : left + side] = tag
        # the retroreflective discs look light grey to a visible-light camera
        yy, xx = np.mgrid[0:height, 0:width]
        for cx, cy in plate.disc_centres:
            u, v = width / 2 + cx * ppm, height / 2 + cy * ppm
            texture[(xx - u) ** 2 + (yy - v) ** 2 <= (plate.disc_radius * ppm) ** 2] = 170.0
        return texture

    @cached_property
    def _rays(self) -> RayTable:
        return ray_table(self.camera, self.size)

    def render(self, pose_at: Callable[[float], Pose], t: float, frame: int = 0) -> np.ndarray:
        """BGR image of the plate moving as ``pose_at`` (T_rgb_body) around mid-exposure ``t``."""
        st, plate = self.settings, self.plate
        width, height = self.size
        half_w, half_h = plate.plate_width / 2, plate.plate_height / 2
        corners = np.array([[-half_w, -half_h, 0], [half_w, -half_h, 0], [half_w, half_h, 0], [-half_w, half_h, 0]])
        start, end = pose_at(t - st.exposure / 2), pose_at(t + st.exposure / 2)
        uv_start = self.camera.project(transform(start, corners))
        uv_end = self.camera.project(transform(end, corners))
        motion = float(np.max(np.linalg.norm(uv_end - uv_start, axis=1)))
        samples = int(np.clip(np.ceil(motion / st.blur_step_px), 1, st.time_samples_max))
        image = np.full((height, width), st.background_grey, np.float32)
        box = np.vstack([uv_start, uv_end])
        u0, v0 = max(int(np.floor(box[:, 0].min())) - 2, 0), max(int(np.floor(box[:, 1].min())) - 2, 0)
        u1, v1 = min(int(np.ceil(box[:, 0].max())) + 3, width), min(int(np.ceil(box[:, 1].max())) + 3, height)
        if u1 > u0 and v1 > v0:
            s = st.supersample
            rays = self._rays.subsample_rays(u0, v0, u1 - u0, v1 - v0, s)
            accum = np.zeros(rays.shape[:2], np.float32)
            ppm = self.TEXTURE_PX_PER_M
            tex_h, tex_w = self.texture.shape
            for tk in exposure_times(t, st.exposure, samples):
                pose = pose_at(float(tk))
                R, p = pose[:3, :3], pose[:3, 3]
                # ray d = (x, y, 1) meets the plane z_body = 0 at s d with n.(s d - p) = 0, n = R e_z
                n = R[:, 2]
                denom = n[0] * rays[..., 0] + n[1] * rays[..., 1] + n[2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    depth = float(n @ p) / denom
                hit = np.stack([depth * rays[..., 0], depth * rays[..., 1], depth], axis=-1) - p
                body = hit @ R  # R^T (hit) per row
                map_x = (body[..., 0] * ppm + tex_w / 2 - 0.5).astype(np.float32)
                map_y = (body[..., 1] * ppm + tex_h / 2 - 0.5).astype(np.float32)
                map_x[~(depth > 0)] = -1e6
                sample = cv2.remap(self.texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                   borderValue=st.background_grey)
                accum += sample
            accum /= samples
            image[v0:v1, u0:u1] = accum.reshape(v1 - v0, s, u1 - u0, s).mean(axis=(1, 3))
        if st.optical_blur_px > 0:
            image = np.asarray(cv2.GaussianBlur(image, (0, 0), st.optical_blur_px), dtype=np.float32)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, frame, 7]).generate_state(1)[0])
        planes = []
        for _ in range(3):
            plane = image + np.float32(st.noise_sigma) * rng.standard_normal(image.shape, dtype=np.float32)
            np.clip(plane + np.float32(0.5), 0, 255, out=plane)
            planes.append(plane.astype(np.uint8))
        return np.dstack(planes)
