"""Test helpers that turn simulator truth into what a perfect front end would report."""

from __future__ import annotations

import numpy as np

from mmtrack.bodies import BodyModel
from mmtrack.marker_image import marker_image_centres
from mmtrack.rig import StereoRig


def true_image_centres(rig: StereoRig, body: BodyModel, T_left_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) left and right pixel positions an ideal detector would give for each marker."""
    return marker_image_centres(rig, body.markers, np.asarray(body.normal), body.marker_diameter / 2,
                                body.marker_type, T_left_body)


def nearest_errors(detected: np.ndarray, truth: np.ndarray, gate: float = 2.0) -> np.ndarray:
    """(K, 2) detection minus truth for each true position that has a detection within ``gate``."""
    errors = []
    for target in truth:
        if len(detected) == 0:
            continue
        distance = np.linalg.norm(detected - target, axis=1)
        k = int(np.argmin(distance))
        if distance[k] <= gate:
            errors.append(detected[k] - target)
    return np.array(errors).reshape(-1, 2)


def rotation_error(R_estimate: np.ndarray, R_truth: np.ndarray) -> np.ndarray:
    """Left-perturbation rotation vector taking the truth to the estimate."""
    import cv2

    return cv2.Rodrigues(R_estimate @ R_truth.T)[0].ravel()
