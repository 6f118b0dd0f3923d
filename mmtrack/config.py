"""Tracker settings from YAML, validated: every tunable with its default.

``tracker.yaml`` has one mapping per stage; any key may be left out. Unknown
keys, wrong types and out-of-range values are refused with a message naming
the key (``detection.threshold_sigmas must be > 0, got -1``). The commented
example ``tracker.yaml`` at the repository's top level lists them all.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mmtrack.bodies import DEFAULT_DISTANCE_TOLERANCE
from mmtrack.detect import DetectorConfig
from mmtrack.errors import ConfigError
from mmtrack.io.files import read_yaml
from mmtrack.match import MatcherConfig


@dataclass(frozen=True)
class TriangulationConfig:
    max_reprojection_px: float = 2.0  # RMS over both views; beyond it a pair is an outlier


@dataclass(frozen=True)
class IdentificationConfig:
    method: str = "hypotheses"  # "hypotheses": test every assignment on the images; "distances": the paper's way
    distance_tolerance: float = DEFAULT_DISTANCE_TOLERANCE  # metres, on each pairwise marker distance...
    distance_sigmas: float = 4.0  # ...or this many sigmas of it, from the points' covariances, if larger
    min_markers: int = 3
    max_hypotheses: int = 32  # assignments tested per body and frame, the most complete first
    test_probability: float = 0.999999  # chi-square test of a hypothesis's fit
    ambiguity_chi2: float = 10.0  # the best must beat every conflicting hypothesis by this much
    marker_gate_probability: float = 0.9999  # a detection this likely to be the marker may be associated with it


@dataclass(frozen=True)
class PoseConfig:
    refine: bool = True  # Gauss-Newton on the reprojection error after Kabsch; false: Arun's pose only, as the paper


@dataclass(frozen=True)
class SmootherConfig:
    """The sliding-window factor graph (see ``mmtrack/smoother.py``)."""

    enabled: bool = True
    lag: float = 0.3  # seconds kept in the window (at least: what is older leaves every fifth frame)
    estimate: str = "filtered"  # what `track` writes: "filtered" (latest) or "smoothed" (lag-delayed)
    # also keep the lag-delayed smoothed estimates (Tracker.smoothed, finish()); each costs a marginal
    # covariance, so they are computed only when asked for. estimate: smoothed implies it.
    smoothed: bool = False
    robust_kernel: str = "cauchy"  # "cauchy", "huber", "geman_mcclure" or "none"
    kernel_width: float = 3.0  # in sigmas of the pixel noise
    pixel_sigma_scale: float = 1.0  # multiplies each detection's own centroid sigma
    pixel_sigma_floor: float = 0.0  # px, added in quadrature (calibration error, residual distortion)
    acceleration_noise: float = 0.3  # m/s^2/sqrt(Hz): white-noise-on-acceleration PSD, translation
    angular_acceleration_noise: float = 0.5  # rad/s^2/sqrt(Hz), rotation
    landmark_sigma: float = 0.00002  # m: how well bodies.yaml knows the markers (raise for hand-measured ones)
    # "fixed": the markers are constants of the graph and their uncertainty is added to each estimate's covariance
    # (updates cost the same whatever the window's length); "estimated": they are variables of the window,
    # refined by its frames, at a cost that grows with the frames in the lag (~0.02 ms a frame an update);
    # "auto": estimated for a body whose file states its markers' sigmas (measured by define/refine), else fixed
    markers: str = "auto"

    @property
    def wants_smoothed(self) -> bool:
        return self.smoothed or self.estimate == "smoothed"

    def pixel_sigma(self, sigma: np.ndarray) -> np.ndarray:
        """A detection's measurement sigma from the blob's own: scaled, then the floor added in quadrature."""
        return np.hypot(np.asarray(sigma, dtype=np.float64) * self.pixel_sigma_scale, self.pixel_sigma_floor)


@dataclass(frozen=True)
class TrackingConfig:
    coast_time: float = 0.5  # s a body unseen is predicted (valid = 0) before it is dropped
    gate_probability: float = 0.999999  # chi-square gate of a frame against the prediction: jumps and outlier sets only
    max_frame_gap: float = 0.25  # s: a longer gap restarts the track (the body may have moved anywhere)
    check_every: int = 30  # frames between identifications of a body that association keeps tracking; 0: never
    # Tracker.track (and `mmtrack track`): detect the next frames in a second process while this one is
    # tracked, on a second core. The same estimates in the same order.
    pipelined: bool = False


@dataclass(frozen=True)
class MarkersConfig:
    persistent_ids: bool = False  # `mmtrack markers`: Kalman-filtered marker identities across frames
    process_noise: float = 5.0  # m/s^2, white acceleration of a marker
    gate_m: float = 0.05  # a new point this far from every prediction starts a new marker


@dataclass(frozen=True)
class CameraConfig:
    """Live capture (``--left /dev/video0``, ``mmtrack/io/capture.py``): applied to each device, then read back."""

    width: int = 0  # pixels; 0: the rig's image_size (twice its width for a side-by-side --stereo device)
    height: int = 0
    fps: float = 30.0
    exposure_us: float = 500.0  # manual exposure, microseconds: the paper's minimal exposure
    gain: float = 0.0  # in the device's own units (V4L2 has no common scale)
    auto_exposure: bool = False
    fourcc: str = ""  # pixel format to ask for, e.g. GREY, YUYV, MJPG; "": the device's default
    queue: int = 2  # frames buffered per camera; when full the oldest is dropped (newest wins)
    pair_window: float = 0.5  # left and right pair when their stamps differ by at most this many frame periods


@dataclass(frozen=True)
class PublishConfig:
    """Live outputs (``--publish ros2|foxglove``) and the frames of ROS 2 bags (``mmtrack/io/ros.py``)."""

    namespace: str = "mmtrack"  # topics /<namespace>/<body>/pose
    frame_id: str = "left_camera_optical_frame"  # the left camera, in ROS's optical-frame convention (z forward)
    child_frame: str = "{body}"  # each body's tf frame; {body} is replaced by the body's name
    foxglove_host: str = "127.0.0.1"  # 0.0.0.0 to serve other machines
    foxglove_port: int = 8765
    # at start-up, wait up to this long for every topic to have a subscriber (DDS discovery takes ~100 ms, a
    # Foxglove client must connect): a pose sent before then reaches no one
    wait_for_subscribers: float = 1.0


@dataclass(frozen=True)
class TrackerConfig:
    detection: DetectorConfig = field(default_factory=DetectorConfig)
    matching: MatcherConfig = field(default_factory=MatcherConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    markers: MarkersConfig = field(default_factory=MarkersConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    publish: PublishConfig = field(default_factory=PublishConfig)


#: allowed values and ranges: key -> (check, description)
_CHOICES = {
    "detection.method": ("fit", "centroid", "paper"),
    "matching.method": ("epipolar", "paper"),
    "smoother.estimate": ("filtered", "smoothed"),
    "smoother.robust_kernel": ("cauchy", "huber", "geman_mcclure", "none"),
    "smoother.markers": ("auto", "fixed", "estimated"),
    "identification.method": ("hypotheses", "distances"),
}
_PROBABILITIES = {"tracking.gate_probability", "identification.test_probability",
                  "identification.marker_gate_probability"}
_NON_NEGATIVE = {"detection.min_peak", "detection.sigma_floor_px", "detection.saturated_floor_px",
                 "matching.radius_weight",
                 "matching.tie_tolerance_px",
                 "smoother.pixel_sigma_floor", "tracking.coast_time", "detection.min_contrast",
                 "tracking.check_every", "identification.ambiguity_chi2",
                 "camera.width", "camera.height", "camera.gain",
                 "publish.wait_for_subscribers"}
_AT_LEAST_ONE = {"detection.max_blobs", "detection.cluttered_blobs", "detection.min_area", "detection.fit_margin_px",
                 "identification.max_hypotheses",
                 "camera.queue", "publish.foxglove_port"}


def _check_range(key: str, value: Any) -> None:
    if key in _CHOICES:
        if value not in _CHOICES[key]:
            raise ValueError(f"must be one of {', '.join(_CHOICES[key])}, got {value!r}")
        return
    if key == "detection.threshold":
        if value != "auto" and not (isinstance(value, (int, float)) and 0 < value < 255):
            raise ValueError(f"must be 'auto' or a grey level between 0 and 255, got {value!r}")
        return
    if key == "identification.min_markers" and value < 3:
        raise ValueError(f"must be at least 3 (a pose needs three markers), got {value}")
    if key == "camera.fourcc" and value and len(value) != 4:
        raise ValueError(f"must be a four-character code such as GREY, YUYV or MJPG (or empty), got {value!r}")
    if key in ("publish.namespace", "publish.frame_id", "publish.child_frame") and not value.strip("/ "):
        raise ValueError("must not be empty")
    if key in _PROBABILITIES and not 0 < value < 1:
        raise ValueError(f"must be between 0 and 1, got {value}")
    if isinstance(value, bool) or isinstance(value, str):
        return
    if not math.isfinite(value):
        # a NaN passes every comparison test below and then silently disables what it feeds
        raise ValueError(f"must be a finite number, got {value}")
    if key in _AT_LEAST_ONE and value < 1:
        raise ValueError(f"must be at least 1, got {value}")
    if key in _NON_NEGATIVE:
        if value < 0:
            raise ValueError(f"must be >= 0, got {value}")
    elif value <= 0:
        raise ValueError(f"must be > 0, got {value}")


def _coerce(key: str, default: Any, value: Any) -> Any:
    if key == "detection.threshold":
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f"must be a string, got {value!r}")
        return value
    raise ValueError("has an unsupported type")  # pragma: no cover


def _section(path: Path, name: str, cls: type, data: Any) -> Any:
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise ConfigError(path, f"{name} must be a mapping of settings")
    defaults = cls()
    known = {f.name: getattr(defaults, f.name) for f in dataclasses.fields(cls)}
    values = {}
    for key, value in data.items():
        full = f"{name}.{key}"
        if key not in known:
            raise ConfigError(path, f"unknown key '{full}' (known: {', '.join(known)})")
        try:
            values[key] = _coerce(full, known[key], value)
            _check_range(full, values[key])
        except ValueError as exc:
            raise ConfigError(path, f"{full} {exc}") from None
    return cls(**values)


def config_from_dict(data: Any, path: str | Path = "tracker.yaml") -> TrackerConfig:
    path = Path(path)
    if data is None:
        return TrackerConfig()
    if not isinstance(data, dict):
        raise ConfigError(path, "expected a mapping of sections (detection, matching, ...)")
    sections = {f.name: f for f in dataclasses.fields(TrackerConfig)}
    values: dict[str, Any] = {}
    for name, section_data in data.items():
        if name not in sections:
            raise ConfigError(path, f"unknown key '{name}' (known: {', '.join(sections)})")
        cls: Any = sections[name].default_factory  # each section's dataclass is its own default factory
        if name == "smoother" and section_data in ("none", False):
            values[name] = SmootherConfig(enabled=False)
            continue
        values[name] = _section(path, name, cls, section_data)
    config = TrackerConfig(**values)
    _check_bounds(path, config)
    return config


#: (lower, upper) settings that must not cross: either alone is in range, together they leave nothing
_BOUNDS = (("detection.min_area", "detection.max_area"), ("matching.min_depth", "matching.max_depth"))


def _check_bounds(path: Path, config: TrackerConfig) -> None:
    for lower, upper in _BOUNDS:
        low = getattr(getattr(config, lower.split(".")[0]), lower.split(".")[1])
        high = getattr(getattr(config, upper.split(".")[0]), upper.split(".")[1])
        if low > high:
            raise ConfigError(path, f"{lower} ({low}) is above {upper} ({high}): nothing can pass both")


def load_config(path: str | Path | None) -> TrackerConfig:
    """Load ``tracker.yaml``; None gives every default."""
    if path is None:
        return TrackerConfig()
    path = Path(path)
    return config_from_dict(read_yaml(path, ConfigError), path)
