"""Frame → blobs: find the images of retroreflectors in one camera frame.

Two methods:

``centroid`` (default)
    Threshold, then per blob the background-subtracted intensity-weighted
    centroid over the blob and a two-pixel ring around it::

        u = sum (I - b) x / sum (I - b)

    Background subtraction without clipping keeps the estimate unbiased, and
    the ring keeps the blur tails that a threshold would cut. Its standard
    deviation under white read noise sigma_n follows from the same sums::

        var(u) = sigma_n^2 sum (x - u)^2 / (sum (I - b))^2

    (the sum over unsaturated pixels only: a clipped pixel carries no read
    noise), which each blob reports so that later stages can weight it. A floor
    is added for what read noise does not explain: the centroid of a sampled
    blob is biased by a fraction of a pixel that depends on where the blob sits
    on the pixel grid ("pixel locking"), ~0.01 px for these discs and ~0.02-0.03
    px once the blob saturates (the clipped edge is sharper than the optics).

``paper``
    The paper's: global threshold → Canny → fill nested contours (outer
    contours only) → ellipse fit; centre = ellipse centre, radius = mean of the
    semi-axes.

The threshold is either fixed (``threshold: 100``, the paper's global threshold)
or ``auto``: ``b + max(k sigma_n, min_contrast)`` from each image's own
background level b and noise sigma_n (median and MAD of a sparse sample of
pixels), so that dim far markers and bright near ones are found without
retuning. On colour frames, pixels where green dominates are dropped first:
visible-light sources look green through the NIR cameras' Bayer filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: spacing of the pixels sampled for background and noise
_SAMPLE_STRIDE = 8
_MAD_TO_SIGMA = 1.4826
_RING = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class DetectorConfig:
    """Settings of the blob detector (``detection:`` in tracker.yaml)."""

    method: str = "centroid"  # "centroid" or "paper"
    threshold: str | float = "auto"  # "auto" or a fixed grey level
    threshold_sigmas: float = 6.0  # auto: this many noise sigmas above the background...
    min_contrast: float = 14.0  # ...but at least this many grey levels
    min_area: int = 2  # pixels above the threshold
    max_area: int = 5000
    max_elongation: float = 4.0  # sqrt of the ratio of the principal second moments
    min_peak: float = 0.0  # brightest pixel above the background
    max_blobs: int = 64
    reject_green: bool = True  # colour frames only
    green_ratio: float = 1.25  # green > ratio * max(red, blue) + 8 is a visible light
    canny_low: float = 50.0  # paper method
    canny_high: float = 150.0
    sigma_floor_px: float = 0.01  # added in quadrature to each blob's centroid sigma...
    saturated_floor_px: float = 0.015  # ...or this, for a blob with saturated pixels (their centroids "pixel-lock")


@dataclass(frozen=True)
class Blobs:
    """The blobs of one frame (the boundary type of this stage).

    Attributes:
        uv: (N, 2) sub-pixel centres, raw (distorted) pixels, OpenCV convention.
        radius: (N,) pixels.
        area: (N,) pixels above the threshold.
        peak: (N,) brightest pixel above the background, grey levels.
        score: (N,) integrated intensity above the background.
        sigma: (N,) estimated standard deviation of each centre, pixels.
        background, noise: the frame's background level and noise sigma.
    """

    uv: np.ndarray
    radius: np.ndarray
    area: np.ndarray
    peak: np.ndarray
    score: np.ndarray
    sigma: np.ndarray
    background: float = 0.0
    noise: float = 0.0

    def __len__(self) -> int:
        return len(self.uv)

    @staticmethod
    def empty(background: float = 0.0, noise: float = 0.0) -> Blobs:
        zeros = np.zeros(0)
        return Blobs(np.zeros((0, 2)), zeros, zeros, zeros, zeros, zeros, background, noise)

    def select(self, keep: np.ndarray) -> Blobs:
        return Blobs(self.uv[keep], self.radius[keep], self.area[keep], self.peak[keep], self.score[keep],
                     self.sigma[keep], self.background, self.noise)


def to_grey(image: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """Grey uint8 frame; on colour frames green-dominant (visible-light) pixels are zeroed."""
    if image.ndim == 2:
        grey = image
    else:
        if image.shape[2] == 4:
            image = image[:, :, :3]
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if config.reject_green:
            blue, green, red = cv2.split(image)
            limit = cv2.max(blue, red).astype(np.float32) * config.green_ratio + 8.0
            grey = grey.copy()
            grey[green.astype(np.float32) > limit] = 0
    if grey.dtype != np.uint8:
        # 16-bit sensors: keep the top 8 bits of the used range
        grey = cv2.convertScaleAbs(grey, alpha=255.0 / max(float(grey.max()), 1.0))
    return grey


def _histogram_median(counts: np.ndarray) -> float:
    cumulative = np.cumsum(counts)
    return float(np.searchsorted(cumulative, cumulative[-1] / 2.0))


def background_and_noise(grey: np.ndarray) -> tuple[float, float]:
    """Median and MAD-derived sigma of a sparse pixel sample (robust to the few bright blobs).

    Computed on the sample's grey-level histogram, which is much cheaper than
    sorting; the median is then a whole grey level, plenty for a threshold.
    """
    counts = np.bincount(grey[::_SAMPLE_STRIDE, ::_SAMPLE_STRIDE].ravel(), minlength=256)
    background = _histogram_median(counts)
    levels = np.arange(256)
    deviation_counts = np.bincount(np.abs(levels - int(background)), weights=counts, minlength=256)
    noise = _MAD_TO_SIGMA * _histogram_median(deviation_counts)
    if noise < 0.5:
        # quantisation: a MAD of 0 means the noise is below one grey level
        near = np.abs(levels - background) <= 3
        mean = np.sum(levels[near] * counts[near]) / max(np.sum(counts[near]), 1)
        noise = float(np.sqrt(np.sum((levels[near] - mean) ** 2 * counts[near]) / max(np.sum(counts[near]), 1))) or 0.5
    return background, noise


def threshold_level(grey: np.ndarray, config: DetectorConfig) -> tuple[float, float, float]:
    background, noise = background_and_noise(grey)
    if config.threshold == "auto":
        level = background + max(config.threshold_sigmas * noise, config.min_contrast)
    else:
        level = float(config.threshold)
    return level, background, noise


class BlobDetector:
    """Configured once, then asked for the blobs of each frame of one camera.

    Keeps its threshold buffer between frames: contour tracing on a buffer
    that stays in cache is several times faster than on a fresh allocation.
    """

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        self._binary: np.ndarray | None = None

    def detect(self, image: np.ndarray) -> Blobs:
        grey = to_grey(image, self.config)
        if self._binary is None or self._binary.shape != grey.shape:
            self._binary = np.empty_like(grey)
        if self.config.method == "paper":
            return _detect_paper(grey, self.config)
        return _detect_centroid(grey, self.config, self._binary)


def detect(image: np.ndarray, config: DetectorConfig | None = None) -> Blobs:
    """Find retroreflector images in one frame (grey or BGR)."""
    return BlobDetector(config).detect(image)


def _detect_centroid(grey: np.ndarray, config: DetectorConfig, binary: np.ndarray) -> Blobs:
    level, background, noise = threshold_level(grey, config)
    cv2.threshold(grey, min(level, 254.0), 255, cv2.THRESH_BINARY, dst=binary)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return Blobs.empty(background, noise)
    height, width = grey.shape
    rects = [cv2.boundingRect(c) for c in contours]
    rows = []
    for index, (x, y, w, h) in enumerate(rects):
        if w * h < config.min_area or w * h > 4 * config.max_area:
            continue
        x0, y0 = max(x - 2, 0), max(y - 2, 0)
        x1, y1 = min(x + w + 2, width), min(y + h + 2, height)
        blob = binary[y0:y1, x0:x1]
        if any(_overlaps(rects[j], (x0, y0, x1 - x0, y1 - y0)) for j in range(len(rects)) if j != index):
            # another blob reaches into this window: keep only this contour's own pixels
            blob = np.zeros_like(blob)
            cv2.drawContours(blob, contours, index, 255, thickness=cv2.FILLED, offset=(-x0, -y0))
        area = cv2.countNonZero(blob)
        if area < config.min_area or area > config.max_area:
            continue
        window = cv2.dilate(blob, _RING, iterations=2)
        patch = grey[y0:y1, x0:x1]
        # Moments of (I - b) over the window, from the raw moments of the masked image and of the
        # mask itself (the mask's are needed for the noise sum anyway): no float image is made.
        mi = cv2.moments(cv2.bitwise_and(patch, window))
        mw = cv2.moments(window, binaryImage=True)
        m00 = mi["m00"] - background * mw["m00"]
        if m00 <= 0:
            continue
        m10, m01 = mi["m10"] - background * mw["m10"], mi["m01"] - background * mw["m01"]
        cu, cv = m10 / m00, m01 / m00
        mu20 = (mi["m20"] - background * mw["m20"]) / m00 - cu * cu
        mu02 = (mi["m02"] - background * mw["m02"]) / m00 - cv * cv
        mu11 = (mi["m11"] - background * mw["m11"]) / m00 - cu * cv
        spread = np.sqrt(((mu20 - mu02) / 2) ** 2 + mu11**2)
        major, minor = (mu20 + mu02) / 2 + spread, (mu20 + mu02) / 2 - spread
        if minor <= 0 or np.sqrt(major / minor) > config.max_elongation:
            continue
        patch_max = int(patch.max())
        peak = float(patch_max - background)
        if peak < config.min_peak:
            continue
        # sum over the window of (x - u)^2, per axis, from the window's own moments; saturated
        # pixels are left out: clipped at full scale, they carry no read noise
        saturated = patch_max >= 255
        if saturated:
            mw = cv2.moments(cv2.bitwise_and(window, (patch < 255).view(np.uint8) * 255), binaryImage=True)
        n = mw["m00"]
        spread_sum = 0.5 * (mw["m20"] - 2 * cu * mw["m10"] + cu * cu * n + mw["m02"] - 2 * cv * mw["m01"] + cv * cv * n)
        floor = config.saturated_floor_px if saturated else config.sigma_floor_px
        sigma = np.sqrt(noise**2 * spread_sum / m00**2 + floor**2)
        rows.append((x0 + cu, y0 + cv, 2.0 * np.sqrt((mu20 + mu02) / 2), area, peak, m00, sigma))
    return _to_blobs(rows, config, background, noise)


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def _to_blobs(rows: list, config: DetectorConfig, background: float, noise: float) -> Blobs:
    if not rows:
        return Blobs.empty(background, noise)
    table = np.array(rows, dtype=np.float64)
    table = table[np.argsort(-table[:, 5])][: config.max_blobs]
    return Blobs(table[:, :2], table[:, 2], table[:, 3], table[:, 4], table[:, 5], table[:, 6], background, noise)


def _detect_paper(grey: np.ndarray, config: DetectorConfig) -> Blobs:
    level, background, noise = threshold_level(grey, config)
    _, thresholded = cv2.threshold(grey, min(level, 254.0), 255, cv2.THRESH_TOZERO)
    edges = cv2.Canny(thresholded, config.canny_low, config.canny_high)
    # Outer contours only: filling nested contours, so that one marker is one detection.
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    rows = []
    for contour in contours:
        filled_area = cv2.contourArea(contour)
        if len(contour) >= 5:
            (cu, cv), (axis_a, axis_b), _ = cv2.fitEllipse(contour)
            radius = (axis_a + axis_b) / 4.0  # mean of the semi-axes
            elongation = max(axis_a, axis_b) / max(min(axis_a, axis_b), 1e-9)
        else:
            (cu, cv), radius = cv2.minEnclosingCircle(contour)
            elongation = 1.0
        area = max(filled_area, np.pi * radius**2)
        if area < config.min_area or area > config.max_area or elongation > config.max_elongation:
            continue
        x, y, w, h = cv2.boundingRect(contour)
        peak = float(grey[y : y + h, x : x + w].max()) - background
        if peak < config.min_peak:
            continue
        # no noise model for the ellipse fit: a fixed quarter-pixel, as the fit's scatter is
        sigma = np.hypot(0.25, config.sigma_floor_px)
        rows.append((cu, cv, radius, area, peak, peak * area, sigma))
    return _to_blobs(rows, config, background, noise)
