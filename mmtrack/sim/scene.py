"""What the simulator renders: markers on rigid bodies moving through time, and light sources that are no markers.

Poses are ``T_left_body`` (4x4), positions in metres, as everywhere (``contracts.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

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


def transform(pose: Pose, points: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ pose[:3, :3].T + pose[:3, 3]
