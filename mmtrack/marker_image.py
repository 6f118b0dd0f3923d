"""Where a marker's image lies: the exact centroid of the image of a disc or a sphere.

A detector measures the centroid of a marker's image, and under perspective that
is *not* the projection of the marker's centre: a disc seen obliquely and near
projects to an ellipse whose centre sits away from the projected disc centre
(0.18 px at 0.5 m and 34 degrees for a 30 mm disc; 0.6 px at 0.4 m and 52
degrees), and a sphere off the optical axis images as an ellipse pushed
outwards. The pose solver and the smoother predict what the detector measures,
so they use these centroids, not plain projections.

The image's outline is the projection of the disc's rim, or of a sphere's limb
(the circle where the cone from the lens touches it); through the lens, the
centroid of that distorted outline is where a detector measures the blob
(:func:`project_image_centroids`). Without distortion the image is a conic and
its centre has a closed form, :func:`disc_image_rays`: a disc
``{c + a e1 + b e2 : a^2 + b^2 <= r^2}`` maps to the normalised plane by the
homography ``H = [e1 e2 c]``, so its image is ``C = H^-T diag(1, 1, -r^2) H^-1``,
whose area centroid is ``-A^-1 b`` for ``C = [[A, b], [b^T, c]]``. Mapping that
centre through the distortion misses a term that grows with the blob and the
lens's curvature (0.1 px for a 35 px blob near the edge of a k1 = -0.29 lens).
"""

from __future__ import annotations

import numpy as np

from mmtrack import camera_kernels
from mmtrack.rig import Camera, StereoRig


def _conic_centres(conics: np.ndarray) -> np.ndarray:
    """(N, 3, 3) conics → (N, 2) centres ``-A^-1 b`` on the normalised plane."""
    return -np.linalg.solve(conics[:, :2, :2], conics[:, :2, 2:3])[:, :, 0]


def disc_image_rays(centres: np.ndarray, normals: np.ndarray, radius: float | np.ndarray) -> np.ndarray:
    """(N, 2) normalised image coordinates of the image centroids of discs (camera frame)."""
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    H_inv = np.linalg.inv(np.stack([e1, e2, centres], axis=2))
    radius2 = np.broadcast_to(np.asarray(radius, dtype=np.float64) ** 2, (len(centres),))
    middle = np.zeros((len(centres), 3, 3))
    middle[:, 0, 0] = middle[:, 1, 1] = 1.0
    middle[:, 2, 2] = -radius2
    conics = np.transpose(H_inv, (0, 2, 1)) @ middle @ H_inv
    return _conic_centres(conics)


#: phases on a marker's outline: Green's integrals by the trapezoid rule converge geometrically, and 12 already
#: agree with a 20,000-gon to 1e-6 px on random lenses and poses (:func:`mmtrack.camera_kernels.outline_centroids`)
OUTLINE_POINTS = 16


def _marker_arrays(centres: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) centres and normals as the kernels take them (normals broadcast to the centres)."""
    centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    return centres, np.ascontiguousarray(np.broadcast_to(np.asarray(normals, dtype=np.float64), centres.shape))


def outline_points(centres: np.ndarray, normals: np.ndarray, radius: float, kind: str,
                   count: int = OUTLINE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(N, count, 3) camera-frame points on each marker's outline, and their derivatives along it.

    A disc's rim, or a sphere's limb (:func:`mmtrack.camera_kernels.outline_circles`), at equally spaced phases p:
    ``middle + ring (cos p e1 + sin p e2)`` and ``ring (-sin p e1 + cos p e2)``.
    """
    middle, e1, e2, ring = camera_kernels.outline_circles(*_marker_arrays(centres, normals), float(radius),
                                                          kind == "sphere")
    phase = 2 * np.pi * np.arange(count) / count
    cosines, sines = np.cos(phase)[None, :, None], np.sin(phase)[None, :, None]
    radial = ring[:, None, None] * (cosines * e1[:, None, :] + sines * e2[:, None, :])
    tangent = ring[:, None, None] * (cosines * e2[:, None, :] - sines * e1[:, None, :])
    return middle[:, None, :] + radial, tangent


def project_image_centroids(camera: Camera, centres: np.ndarray, normals: np.ndarray, radius: float,
                            kind: str) -> np.ndarray:
    """(N, 2) distorted pixels where an ideal detector puts each marker (camera-frame centres and normals).

    The centroid of the marker's image *in the distorted image*: its outline
    (:func:`outline_points`) through the lens, and the area centroid inside it by
    Green's theorem (:func:`mmtrack.camera_kernels.outline_centroids` has the
    integrals). A retroreflector's image is uniformly bright, so this is its
    intensity centroid too. Mapping the undistorted conic centre through the
    distortion instead misses a second-order term that grows with the blob's size
    and the lens's curvature: 0.05-0.1 px for a 20 px blob near the edge of a
    k1 = -0.3 lens.
    """
    if camera.kernel_coefficients is not None:
        return camera_kernels.marker_outline_centroids(camera.kernel_intrinsics, camera.kernel_coefficients,
                                                       *_marker_arrays(centres, normals), float(radius),
                                                       kind == "sphere", OUTLINE_POINTS)
    # lens models the kernels lack: the same integrals, the lens's Jacobian from distort_normalized
    from mmtrack.rig import distort_normalized

    points, tangents = outline_points(centres, normals, radius, kind)
    count, samples = points.shape[:2]
    depth = points[..., 2:3]
    xy = points[..., :2] / depth
    dxy = (tangents[..., :2] - xy * tangents[..., 2:3]) / depth
    uv, J = distort_normalized(camera.K, camera.D, xy.reshape(-1, 2))
    duv = np.einsum("nij,nj->ni", J, dxy.reshape(-1, 2))
    u, v = uv[:, 0].reshape(count, samples), uv[:, 1].reshape(count, samples)
    du, dv = duv[:, 0].reshape(count, samples), duv[:, 1].reshape(count, samples)
    area = (u * dv - v * du).sum(axis=1)
    centroid = np.stack([(u * u * dv).sum(axis=1), -(v * v * du).sum(axis=1)], axis=1)
    # a disc seen edge-on: its image is a segment, centred where its outline is
    flat = np.abs(area) * np.pi / samples < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        centroid = centroid / area[:, None]
    centroid[flat] = np.stack([u[flat].mean(axis=1), v[flat].mean(axis=1)], axis=1)
    return centroid


def marker_image_centres(rig: StereoRig, markers: np.ndarray, normal: np.ndarray, radius: float, kind: str,
                         T_left_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) left and right pixels where an ideal detector puts each marker of a body at T_left_body."""
    R, t = T_left_body[:3, :3], T_left_body[:3, 3]
    centres = np.asarray(markers, dtype=np.float64) @ R.T + t
    normals = np.broadcast_to(R @ np.asarray(normal, dtype=np.float64), centres.shape)
    left = project_image_centroids(rig.left, centres, normals, radius, kind)
    right = project_image_centroids(rig.right, rig.to_right_frame(centres), normals @ rig.R.T, radius, kind)
    return left, right


def image_centroid_shift(rig: StereoRig, markers: np.ndarray, normal: np.ndarray, radius: float, kind: str,
                         R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) left and right pixel shifts from each marker's projected centre to its image centroid.

    Subtracted from a detection, it gives the measurement of the projected
    centre that projection models predict. It varies slowly with the pose, so
    evaluating it at a prediction or a first fit is accurate to second order.
    """
    if rig.left.kernel_coefficients is not None and rig.right.kernel_coefficients is not None:
        return camera_kernels.stereo_centroid_shifts(
            rig.left.kernel_intrinsics, rig.left.kernel_coefficients, rig.right.kernel_intrinsics,
            rig.right.kernel_coefficients, rig.R, rig.T, np.ascontiguousarray(markers, dtype=np.float64),
            np.asarray(normal, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
            np.asarray(t, dtype=np.float64), float(radius), kind == "sphere", OUTLINE_POINTS)
    centres = np.asarray(markers, dtype=np.float64) @ R.T + t
    normals = R @ np.asarray(normal, dtype=np.float64)
    shifts = []
    for camera, points, directions in ((rig.left, centres, normals),
                                       (rig.right, rig.to_right_frame(centres), rig.R @ normals)):
        shifts.append(project_image_centroids(camera, points, directions, radius, kind) - camera.project(points))
    return shifts[0], shifts[1]
