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
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from mmtrack.rig import StereoRig
from mmtrack.sim.rays import (
    RayTable,
    coverage_disc,
    coverage_sphere,
    exposure_samples,
    exposure_times,
    quantise,
    ray_table,
)
from mmtrack.sim.scene import Pose, Scene, SimMarker, transform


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
        return exposure_samples(motion, st.blur_step_px, st.max_time_samples)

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
                    inside = coverage_disc(ray_patch, centres[k], normals[k], marker.radius)
                else:
                    inside = coverage_sphere(ray_patch, centres[k], marker.radius)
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
            out.append(quantise(plane, st.saturation))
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
