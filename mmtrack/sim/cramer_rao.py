"""Cramér–Rao bounds from the image model: what no detector or pose solver can beat.

The expected grey level of a pixel is ``mu(theta)``, the renderer's noise-free
signal plus background, for parameters theta (a blob's centre, a body's pose).
Its noise is Gaussian with variance ``read^2 + shot * mu + 1/12`` (read noise,
shot noise, quantisation), and a pixel clipped at full scale is a censored
observation. The Fisher information is::

    F = sum_pixels (d mu / d theta)(d mu / d theta)^T w(mu)

with ``w`` from :func:`pixel_information_weight`, and any unbiased estimator's
covariance is at least ``F^-1``.

Two uses: :func:`blob_cramer_rao` for one blob (the detection benchmark's
synthetic blobs: a disc swept along a motion, blurred by a Gaussian PSF and
integrated over pixels, on a background with a gradient) and :func:`pose_cramer_rao`
for a body's pose in a rendered frame (derivatives of the renderer's own
signal, so optics, motion blur and radiometry are exactly the frames').
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from scipy.stats import norm

from mmtrack.geometry import so3_exp
from mmtrack.sim.nir import NirRenderer, NirSettings
from mmtrack.sim.scene import Scene, SceneBody


def pixel_information_weight(mean: np.ndarray, read_noise: float, shot_noise: float = 0.0,
                             saturation: float = 255.0) -> np.ndarray:
    """Per pixel ``1 / variance`` of the grey level, times the share of information saturation leaves.

    A pixel clipped at full scale carries, about its mean, the Fisher information
    of a right-censored Gaussian (the Tobit model)::

        (1/s^2) [Phi(z) - z phi(z) + phi(z)^2 / (1 - Phi(z))],   z = (full scale - mean) / s

    which is ``1/s^2`` far below saturation and falls to zero once the pixel is
    always saturated.
    """
    variance = read_noise**2 + shot_noise * np.maximum(mean, 0.0) + 1.0 / 12.0
    sigma = np.sqrt(variance)
    z = (saturation - 0.5 - mean) / sigma
    tail = norm.sf(z)
    share = norm.cdf(z) - z * norm.pdf(z) + np.where(tail > 1e-300, norm.pdf(z) ** 2 / np.maximum(tail, 1e-300), 0.0)
    return np.clip(share, 0.0, 1.0) / variance


# --------------------------------------------------------------------------
# one blob
# --------------------------------------------------------------------------
#: sub-samples per pixel side: the synthetic blob is integrated over each pixel on this grid
BLOB_SUBSAMPLES = 6


def blob_signal(size: tuple[int, int], centre: tuple[float, float], diameter: float, psf_sigma: float,
                blur: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Noise-free image of a face-on disc (unit brightness) as the renderer makes one.

    Soft coverage of the disc on a sub-sample grid (see :mod:`mmtrack.sim.rays`),
    swept along the motion ``blur`` (px over the exposure, centred on ``centre``)
    by a line kernel, blurred by the Gaussian PSF, then integrated over pixels.
    """
    from mmtrack.sim.rays import soft_coverage

    height, width = size
    s = BLOB_SUBSAMPLES
    # only the pixels the blob reaches are rendered
    reach_px = int(np.ceil(diameter / 2 + np.hypot(*blur) / 2 + 4 * psf_sigma + 3))
    u0, v0 = max(int(centre[0]) - reach_px, 0), max(int(centre[1]) - reach_px, 0)
    u1, v1 = min(int(centre[0]) + reach_px + 1, width), min(int(centre[1]) + reach_px + 1, height)
    v, u = np.mgrid[0 : (v1 - v0) * s, 0 : (u1 - u0) * s]
    x, y = u0 + (u + 0.5) / s - 0.5, v0 + (v + 0.5) / s - 0.5
    fine = soft_coverage(np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2) - diameter / 2).astype(np.float32)
    length = float(np.hypot(*blur))
    if length * s >= 1.0:
        reach = int(np.ceil(length * s / 2)) + 1
        kernel = np.zeros((2 * reach + 1, 2 * reach + 1), np.float32)
        steps = max(int(np.ceil(length * s * 2)), 2)
        for f in (np.arange(steps) + 0.5) / steps - 0.5:  # points of the sweep, bilinear into the kernel
            px, py = reach + f * blur[0] * s, reach + f * blur[1] * s
            i, j = int(np.floor(px)), int(np.floor(py))
            a, b = px - i, py - j
            kernel[j, i] += (1 - a) * (1 - b)
            kernel[j, i + 1] += a * (1 - b)
            kernel[j + 1, i] += (1 - a) * b
            kernel[j + 1, i + 1] += a * b
        fine = np.asarray(cv2.filter2D(fine, -1, kernel / kernel.sum(), borderType=cv2.BORDER_CONSTANT))
    if psf_sigma > 0:
        fine = np.asarray(cv2.GaussianBlur(fine, (0, 0), psf_sigma * s, borderType=cv2.BORDER_CONSTANT))
    image = np.zeros((height, width))
    image[v0:v1, u0:u1] = fine.reshape(v1 - v0, s, u1 - u0, s).mean(axis=(1, 3))
    return image


def blob_cramer_rao(size: tuple[int, int], centre: tuple[float, float], diameter: float, psf_sigma: float,
                    contrast: float, background: np.ndarray | float, read_noise: float, shot_noise: float = 0.0,
                    blur: tuple[float, float] = (0.0, 0.0), step: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """(2, 2) bound on a blob's centre, and its expected image (peak ``contrast`` over ``background``).

    Derivatives are central differences of :func:`blob_signal` in the centre.
    """
    image = blob_signal(size, centre, diameter, psf_sigma, blur)
    scale = contrast / image.max()
    mean = scale * image + background
    weight = pixel_information_weight(mean, read_noise, shot_noise)
    rows = []
    for axis in range(2):
        offset = (step, 0.0) if axis == 0 else (0.0, step)
        plus = (centre[0] + offset[0], centre[1] + offset[1])
        minus = (centre[0] - offset[0], centre[1] - offset[1])
        difference = blob_signal(size, plus, diameter, psf_sigma, blur) - blob_signal(
            size, minus, diameter, psf_sigma, blur)
        rows.append(scale * difference.ravel() / (2 * step))
    gradient = np.array(rows)
    return np.linalg.inv((gradient * weight.ravel()) @ gradient.T), mean


def expose(mean: np.ndarray, read_noise: float, shot_noise: float, rng: np.random.Generator) -> np.ndarray:
    """A uint8 frame of an expected image: read and shot noise, quantised, clipped."""
    sigma = np.sqrt(read_noise**2 + shot_noise * np.maximum(mean, 0.0))
    return np.clip(np.floor(mean + sigma * rng.standard_normal(mean.shape) + 0.5), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------
# a body's pose
# --------------------------------------------------------------------------
def pose_cramer_rao(renderer: NirRenderer, scene_body: SceneBody, t: float, lever: float,
                    step: float = 2e-5) -> np.ndarray:
    """(6, 6) bound on one body's pose at time t, order (x, y, z, rot_x, rot_y, rot_z), left frame.

    ``xi`` is the contract's perturbation of ``T_left_body`` (``t + dt``,
    ``exp(dtheta) R``), the same over the exposure; derivatives are central
    differences of the renderer's noise-free signal of this body alone, steps of
    ``step`` metres and ``step / lever`` radians (``lever``: the markers'
    largest distance from the body's origin), so every step moves the markers by
    about the same amount. The bound assumes the image model known (the markers'
    size and brightness): for symmetric blobs those are nearly orthogonal to the
    pose, so estimating them costs little.
    """
    settings: NirSettings = renderer.settings
    base_pose: Callable[[float], np.ndarray] = scene_body.pose_at

    def signal(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rotate = so3_exp(delta[3:])

        def moved(tk: float) -> np.ndarray:
            T = base_pose(tk).copy()
            T[:3, :3] = rotate @ T[:3, :3]
            T[:3, 3] += delta[:3]
            return T

        return renderer.render_signal(Scene([SceneBody(scene_body.name, scene_body.markers, moved)]), t)

    background = renderer.background_level()
    means = signal(np.zeros(6))
    derivatives: list[list[np.ndarray]] = [[], []]
    for axis in range(6):
        delta = np.zeros(6)
        delta[axis] = step if axis < 3 else step / max(lever, 0.02)
        plus, minus = signal(delta), signal(-delta)
        for side in range(2):
            derivatives[side].append(((plus[side].astype(np.float64) - minus[side]) / (2 * delta[axis])).ravel())
    information = np.zeros((6, 6))
    for side in range(2):
        # only the pixels some derivative touches matter, a few thousand of a million: they alone are gathered
        # and weighed (the weight's normal tails over a whole frame cost more than the rest of the bound)
        touched = np.flatnonzero(np.logical_or.reduce([d != 0 for d in derivatives[side]]))
        columns = np.stack([d[touched] for d in derivatives[side]])
        weight = pixel_information_weight((means[side] + background).ravel()[touched], settings.noise_sigma,
                                          settings.shot_noise, settings.saturation)
        information += (columns * weight) @ columns.T
    return np.linalg.inv(information)
