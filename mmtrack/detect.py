"""Frame → blobs: find the images of retroreflectors in one camera frame.

Three methods:

``fit`` (default)
    Threshold, connected components of the pixels above it, then per blob the
    weighted least-squares fit of an image model — a disc blurred by the optics,
    on an elliptical metric (oblique discs, motion blur), over a local plane of
    background — whose centre is the blob's position (``mmtrack/blob_kernels.py``
    has the model). Each pixel is weighted by its own noise (read noise and the
    shot noise of its light), so the centre reaches the Cramér–Rao bound of the
    image (``mmtrack bench --detection``: 0.9-1.2x over blobs 2.5-20 px wide),
    on any background level and gradient, where an intensity-weighted centroid is
    1.5-4x above it: a centroid weights every pixel of its window alike, and on a
    small dim blob most of them are noise. The inverse of the fit's information
    is the centre's covariance, which each blob reports as ``sigma`` so that later
    stages can weight it. The shot-noise level is learned from the fits' own
    residuals as frames arrive.

``centroid``
    The plain floor-subtracted centroid of the pixels above the threshold,
    ``u = sum (I - b) x / sum (I - b)``, with its read-noise sigma
    ``sigma_n^2 sum (x - u)^2 / (sum (I - b))^2``: cheaper, 1.5-4x less precise.

``paper``
    The paper's: global threshold → Canny → fill nested contours (outer
    contours only) → ellipse fit; centre = ellipse centre, radius = mean of the
    semi-axes.

A small floor is added to every sigma for what the noise does not explain: the
sampled image of a disc is not exactly the model ("pixel locking"), a bias of a
few thousandths of a pixel for the fit (~0.01 px for centroids).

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

from mmtrack import blob_kernels

#: spacing of the pixels sampled for background and noise
_SAMPLE_STRIDE = 8


@dataclass(frozen=True)
class DetectorConfig:
    """Settings of the blob detector (``detection:`` in tracker.yaml)."""

    method: str = "fit"  # "fit", "centroid" or "paper"
    threshold: str | float = "auto"  # "auto" or a fixed grey level
    threshold_sigmas: float = 6.0  # auto: this many noise sigmas above the background...
    min_contrast: float = 8.0  # ...but at least this many grey levels
    min_area: int = 2  # pixels above the threshold
    max_area: int = 5000
    max_elongation: float = 4.0  # sqrt of the ratio of the principal second moments
    min_peak: float = 0.0  # brightest pixel above the background
    max_blobs: int = 64
    # a frame with more candidate blobs than this (sun through foliage, a noisy sensor) is measured by plain
    # centroids: the model fit costs ~0.1-2 ms a blob, and thousands would stall the stream
    cluttered_blobs: int = 256
    reject_green: bool = True  # colour frames only
    green_ratio: float = 1.25  # green > ratio * max(red, blue) + 8 is a visible light
    canny_low: float = 50.0  # paper method
    canny_high: float = 150.0
    psf_sigma_px: float = 0.7  # fit: the optics' blur (Gaussian sigma, pixels) the model expects, loosely
    fit_margin_px: int = 3  # fit: background pixels around each blob's box
    sigma_floor_px: float = 0.002  # added in quadrature to each blob's sigma (the model is not the sampled disc)...
    saturated_floor_px: float = 0.003  # ...or this, for a blob with saturated pixels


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
        cluttered: the number of candidate blobs when the frame had more than
            ``cluttered_blobs`` (and was measured by centroids); 0 otherwise.
    """

    uv: np.ndarray
    radius: np.ndarray
    area: np.ndarray
    peak: np.ndarray
    score: np.ndarray
    sigma: np.ndarray
    background: float = 0.0
    noise: float = 0.0
    cluttered: int = 0

    def __post_init__(self) -> None:
        # One memory layout whatever made the blobs (a fit's table, a centroid's, a pipe, an empty frame): each
        # other layout is another compiled version of every kernel downstream, loaded the first time it appears.
        # Plain numbers, whichever estimator gave them: a numpy scalar costs as much to send to another process
        # as an array does (the pipelined mode), and would make the two modes' blobs differ in type. Written
        # to the instance's dict at once: the frozen dataclass's setattr, nine times, cost more than the rest.
        layout, real = np.ascontiguousarray, np.float64
        self.__dict__.update(uv=layout(self.uv, dtype=real), radius=layout(self.radius, dtype=real),
                             area=layout(self.area, dtype=real), peak=layout(self.peak, dtype=real),
                             score=layout(self.score, dtype=real), sigma=layout(self.sigma, dtype=real),
                             background=float(self.background), noise=float(self.noise),
                             cluttered=int(self.cluttered))

    @classmethod
    def from_kernel(cls, uv: np.ndarray, radius: np.ndarray, area: np.ndarray, peak: np.ndarray, score: np.ndarray,
                    sigma: np.ndarray, background: float, noise: float, cluttered: int) -> Blobs:
        """Blobs from :func:`mmtrack.blob_kernels.detect_blobs`' results, which are in the one layout and plain
        numbers already: ``__post_init__``'s conversions would return them as they are, and with the frozen
        init they cost 3.3 us a frame's Blobs, against 0.7 written straight to the instance's dict."""
        blobs = object.__new__(cls)
        blobs.__dict__.update(uv=uv, radius=radius, area=area, peak=peak, score=score, sigma=sigma,
                              background=background, noise=noise, cluttered=cluttered)
        return blobs

    def __len__(self) -> int:
        return len(self.uv)

    @staticmethod
    def empty(background: float = 0.0, noise: float = 0.0) -> Blobs:
        zeros = np.zeros(0)
        return Blobs(np.zeros((0, 2)), zeros, zeros, zeros, zeros, zeros, background, noise)

    def select(self, keep: np.ndarray) -> Blobs:
        return Blobs(self.uv[keep], self.radius[keep], self.area[keep], self.peak[keep], self.score[keep],
                     self.sigma[keep], self.background, self.noise, self.cluttered)


def to_grey(image: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """Grey uint8 frame; on colour frames green-dominant (visible-light) pixels are zeroed."""
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        grey = image
    else:
        if image.shape[2] == 4:
            image = image[:, :, :3]
        if image.dtype not in (np.uint8, np.uint16, np.float32):
            image = image.astype(np.float32)  # the depths cvtColor takes
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if config.reject_green:
            # in uint8 throughout (float planes cost 7x): the limit ratio*max(b, r) + 8 saturates at 255, which
            # no green exceeds; beta 7.501 makes the rounding a floor, so green > limit holds as in real numbers
            blue, green, red = cv2.split(image)
            limit = cv2.convertScaleAbs(cv2.max(blue, red), alpha=config.green_ratio, beta=7.501)
            grey = cv2.bitwise_and(grey, cv2.compare(green, limit, cv2.CMP_LE))
    if grey.dtype != np.uint8:
        # 16-bit sensors: keep the top 8 bits of the used range
        grey = cv2.convertScaleAbs(grey, alpha=255.0 / max(float(grey.max()), 1.0))
    return grey


def background_and_noise(grey: np.ndarray) -> tuple[float, float]:
    """Background level and noise sigma of a frame, from a sparse sample of pixels and their right neighbours.

    Noise: the interquartile range of neighbour differences, ``IQR / 1.349 / sqrt 2``,
    which a smooth background gradient does not reach and the few bright blobs
    do not move. Where the background is clipped at zero (more than a tenth of
    the sample is black) differences shrink with the clipping, so the upper
    middle of the grey levels serves instead: ``(q90 - q75) / 0.607``.
    Background: ``q75 - 0.674 sigma``, which clipping at zero does not distort.
    Quantiles are read off histograms with each integer spread over its bin, so
    that they are not rounded to whole grey levels (25 % off at sigma ~2). The
    noise is the background's, quantisation included; never below half a grey level.
    (Compiled, :func:`mmtrack.blob_kernels.background_and_noise`: the detector computes it within its own pass.)
    """
    return blob_kernels.background_and_noise(*blob_kernels.sample_statistics(grey, _SAMPLE_STRIDE))


def _fixed_threshold(config: DetectorConfig) -> float:
    """The configured grey level, or NaN for ``auto``."""
    return np.nan if config.threshold == "auto" else float(config.threshold)


def threshold_for(background: float, noise: float, config: DetectorConfig) -> float:
    """The grey level above which a pixel is a candidate, for a frame of this background and noise."""
    return blob_kernels.threshold_for(background, noise, _fixed_threshold(config), config.threshold_sigmas,
                                      config.min_contrast)


def threshold_level(grey: np.ndarray, config: DetectorConfig) -> tuple[float, float, float]:
    background, noise = background_and_noise(grey)
    return threshold_for(background, noise, config), background, noise


#: :func:`blob_kernels.detect_blobs`' settings from the config: fixed threshold, threshold sigmas, min contrast
_SettingsBeforeKappa = tuple[float, float, float]
#: ...and min/max area, min peak, max elongation, max/cluttered blobs, centroids only, psf sigma, fit margin, floors
_SettingsAfterKappa = tuple[float, float, float, float, int, int, bool, float, int, float, float]


class BlobDetector:
    """Configured once, then asked for the blobs of each frame of one camera.

    Keeps what is worth keeping between frames: the estimate of the camera's shot noise
    (``kappa``, grey levels of variance per grey level of light) learned from
    the fits' residuals.
    """

    #: each frame's shot-noise sums are added to the previous ones' times this (memory of ~20 frames)
    SHOT_NOISE_MEMORY = 0.95

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        self._shot_sums = (0.0, 0.0)
        self.kappa = 0.0
        #: the config the kernel's settings were read from, and those before kappa and after it
        self._settings: tuple[DetectorConfig, _SettingsBeforeKappa, _SettingsAfterKappa] | None = None

    def detect(self, image: np.ndarray) -> Blobs:
        grey = to_grey(image, self.config)
        if self.config.method == "paper":
            return _detect_paper(grey, self.config)
        return self._detect_components(grey)

    def _kernel_settings(self) -> tuple[_SettingsBeforeKappa, _SettingsAfterKappa]:
        """The config's numbers as :func:`blob_kernels.detect_blobs` takes them, before and after kappa; read
        again only when ``config`` is replaced (it is frozen)."""
        config = self.config
        if self._settings is None or self._settings[0] is not config:
            before = (_fixed_threshold(config), float(config.threshold_sigmas), float(config.min_contrast))
            after = (float(config.min_area), float(config.max_area), float(config.min_peak),
                     float(config.max_elongation), int(config.max_blobs), int(config.cluttered_blobs),
                     config.method == "centroid", float(config.psf_sigma_px), int(config.fit_margin_px),
                     float(config.sigma_floor_px), float(config.saturated_floor_px))
            self._settings = (config, before, after)
        return self._settings[1], self._settings[2]

    def _detect_components(self, grey: np.ndarray) -> Blobs:
        # A blob the model fits poorly — two markers merged, a big disc bent by a strong lens — keeps its place:
        # the fit then reports the light's centroid with its disagreement from the model's centre added to the
        # uncertainty, and it is the gates downstream that tell a merged blob from its markers' predictions.
        (fixed_threshold, threshold_sigmas, min_contrast), after = self._kernel_settings()
        (uv, radius, area, peak, score, sigma, cluttered, fitted, shot_sums, background,
         noise) = blob_kernels.detect_blobs(np.ascontiguousarray(grey), _SAMPLE_STRIDE, fixed_threshold,
                                            threshold_sigmas, min_contrast, self.kappa, *after)
        if fitted:
            self._learn_shot_noise(float(shot_sums[0]), float(shot_sums[1]))
        return Blobs.from_kernel(uv, radius, area, peak, score, sigma, background, noise, cluttered)

    def _learn_shot_noise(self, residual_sum: float, signal_sum: float) -> None:
        """``kappa = sum (r^2 - var_bg) signal / sum signal^2`` over the converged fits of recent frames."""
        memory = self.SHOT_NOISE_MEMORY
        residuals, signals = memory * self._shot_sums[0] + residual_sum, memory * self._shot_sums[1] + signal_sum
        self._shot_sums = (residuals, signals)
        if signals > 0:
            self.kappa = max(residuals / signals, 0.0)


def detect(image: np.ndarray, config: DetectorConfig | None = None) -> Blobs:
    """Find retroreflector images in one frame (grey or BGR)."""
    return BlobDetector(config).detect(image)


def synthetic_marker_light(distance: np.ndarray, radius: float) -> np.ndarray:
    """Grey levels of a retroreflector as a minimal exposure sees it, at ``distance`` pixels from its centre: a
    disc of ``radius`` 200 levels bright with a soft edge (half a pixel), which the blob model fits exactly."""
    return 200.0 / (1.0 + np.exp((distance - radius) / 0.5))


def warm_up(config: DetectorConfig | None = None) -> int:
    """Detect a synthetic frame with throwaway detectors, so that every compiled kernel of this process is loaded
    before the first real frame (numba loads each from its cache on its first call: a second or more on a
    small computer). Returns the blobs found: two, a round disc and one swept by motion (both fits run).
    """
    rows, columns = np.mgrid[0:64, 0:96]
    image = np.full((64, 96), 12.0)
    for u, v, sweep in ((24.0, 32.0, 0.0), (68.0, 32.0, 6.0)):
        # a disc of radius 4 with soft edges, swept along the rows: the distance to its segment
        along = np.clip(columns - u, -sweep, sweep)
        distance = np.hypot(columns - u - along, rows - v)
        image += synthetic_marker_light(distance, 4.0)
    grey = np.clip(image, 0, 255).astype(np.uint8)
    return len(BlobDetector(config).detect(grey))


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
