"""Shared fixtures. The real data lives beside the repository in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mmtrack.rig import Camera, StereoRig

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data; a missing one fails the test (it is never skipped)."""
    path = SHARED_DATA.joinpath(*parts)
    assert path.exists(), f"real data missing: {path} (tests expect ../shared beside the repository)"
    return path


def make_rig(distortion: bool = True, baseline: float = 0.10) -> StereoRig:
    """A wide-angle side-by-side pair like the paper's ArduCams (640x480, ~100 deg HFOV)."""
    K = np.array([[270.0, 0.0, 319.5], [0.0, 270.0, 239.5], [0.0, 0.0, 1.0]])
    D = np.array([-0.30, 0.09, 0.0005, -0.0003, -0.012]) if distortion else np.zeros(5)
    K2 = K.copy()
    K2[0, 0], K2[1, 1], K2[0, 2] = 272.0, 271.0, 322.0
    D2 = D * 1.05 if distortion else np.zeros(5)
    rvec = np.array([0.004, -0.012, 0.003])
    import cv2

    R, _ = cv2.Rodrigues(rvec)
    return StereoRig((640, 480), Camera(K, D), Camera(K2, D2), R, np.array([-baseline, 0.001, 0.0005]))


@pytest.fixture
def rig() -> StereoRig:
    return make_rig()
