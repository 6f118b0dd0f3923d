"""RGB frames (``RgbRenderer``): the paper's plate, white with a tag36h11 AprilTag, seen by the RGB camera between
the IR pair with its longer exposure; the same rays, exposure sampling and quantising as the NIR frames
(:mod:`mmtrack.sim.rays`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from mmtrack.rig import Camera
from mmtrack.sim.rays import RayTable, exposure_samples, exposure_times, quantise, ray_table
from mmtrack.sim.scene import Pose, transform


@dataclass(frozen=True)
class RgbSettings:
    exposure: float = 15e-3  # an auto-exposed RGB camera indoors: far longer than the IR 500 us
    supersample: int = 6  # 36 rays a pixel: a tag's edges fall within 1/12 px (3 left +-1 % of scale per pose)
    max_time_samples: int = 16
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
        samples = exposure_samples(motion, st.blur_step_px, st.max_time_samples)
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
            planes.append(quantise(plane, 255.0))
        return np.dstack(planes)
