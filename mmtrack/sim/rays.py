"""What both renderers share: rays through a camera's own lens at sub-pixel samples, a marker's coverage of
them, the exposure's time samples, and the sensor's quantising.

Every pixel is split into S x S sub-samples at OpenCV's convention (pixel (0, 0)'s
centre at (0, 0), so a pixel covers [u - 1/2, u + 1/2]). Rays come from a
per-camera table at pixel nodes, computed once with a converged inverse
distortion and interpolated bilinearly between nodes (``cv2.resize``, whose
pixel-centre convention lands exactly on the sub-sample grid); the
interpolation error is ~1e-5 px for these lenses.
"""

from __future__ import annotations

import cv2
import numpy as np

from mmtrack.rig import Camera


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


def soft_coverage(distance: np.ndarray) -> np.ndarray:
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


def coverage_disc(rays: np.ndarray, centre: np.ndarray, normal: np.ndarray, radius: float) -> np.ndarray:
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
    return soft_coverage(distance)


def coverage_sphere(rays: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    x, y = rays[..., 0], rays[..., 1]
    d_dot_c = x * centre[0] + y * centre[1] + centre[2]
    d_dot_d = x * x + y * y + 1.0
    # distance of the centre from the ray, minus r: |c|^2 - (d.c)^2 / |d|^2 is its square
    distance = np.sqrt(np.maximum(float(centre @ centre) - d_dot_c * d_dot_c / d_dot_d, 0.0)) - radius
    return soft_coverage(np.where(d_dot_c > 0, distance, 10.0 * radius))


def exposure_times(t_mid: float, exposure: float, samples: int) -> np.ndarray:
    """Sample times spread uniformly across an exposure centred on ``t_mid``."""
    return t_mid + exposure * ((np.arange(samples) + 0.5) / samples - 0.5)


def exposure_samples(motion_px: float, blur_step_px: float, max_samples: int) -> int:
    """How many time samples an exposure needs: one per ``blur_step_px`` of image motion, 1 to ``max_samples``."""
    return int(np.clip(np.ceil(motion_px / blur_step_px), 1, max_samples))


def quantise(plane: np.ndarray, saturation: float) -> np.ndarray:
    """A float32 plane of grey levels (noise added) → uint8: rounded, clipped at 0 and ``saturation``."""
    np.clip(plane + np.float32(0.5), 0, saturation, out=plane)
    return plane.astype(np.uint8)
