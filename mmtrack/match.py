"""Blobs of the left and right image → stereo pairs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StereoMatches:
    """Matched detections of one frame (the boundary type of this stage).

    Attributes:
        uv_left, uv_right: (N, 2) raw (distorted) pixel centres of each pair.
        left_index, right_index: (N,) indices into the frame's left/right blobs.
        radius_px: (N,) mean of the two blobs' radii, pixels.
        cost: (N,) the matcher's cost of each pair (Sampson distance in px, or
            Algorithm 1's geometry error).
        unmatched_left, unmatched_right: indices of blobs left without a partner.
        ambiguous: True when the matcher could not decide (Algorithm 1's outcome).
    """

    uv_left: np.ndarray
    uv_right: np.ndarray
    left_index: np.ndarray
    right_index: np.ndarray
    radius_px: np.ndarray
    cost: np.ndarray
    unmatched_left: np.ndarray
    unmatched_right: np.ndarray
    ambiguous: bool = False

    def __len__(self) -> int:
        return len(self.uv_left)
