"""Where the detector should see a marker: checked against the renderer's own noise-free images."""

from __future__ import annotations

import numpy as np
import pytest

from mmtrack.marker_image import disc_image_rays, image_centroid_shift, project_image_centroids
from mmtrack.rig import Camera, StereoRig
from mmtrack.sim.nir import NirRenderer, NirSettings
from mmtrack.sim.scene import Scene, SceneBody, SimMarker

K = np.array([[430.0, 0.0, 640.0], [0.0, 430.0, 400.0], [0.0, 0.0, 1.0]])
STRONG = np.array([-0.29, 0.06, 0.0, 0.0, 0.0])


def rendered_centroid(camera: Camera, marker: SimMarker, pose: np.ndarray) -> np.ndarray:
    rig = StereoRig((1280, 800), camera, camera, np.eye(3), np.array([-0.1, 0.0, 0.0]))
    settings = NirSettings(noise_sigma=0.0, background=0.0, gain=100.0, optical_blur_px=0.5)
    image, _ = NirRenderer(rig, settings).render_signal(Scene([SceneBody("m", [marker], lambda t: pose)]), 0.0)
    v, u = np.nonzero(image > 1e-5)
    w = image[v, u].astype(np.float64)
    return np.array([(u * w).sum() / w.sum(), (v * w).sum() / w.sum()])


@pytest.mark.parametrize("kind", ["disc", "sphere"])
def test_outline_centroid_is_the_image_centroid_through_a_strong_lens(kind: str) -> None:
    """A 40 mm marker 0.5 m away near the corner of a k1 = -0.29 lens: a 35 px blob."""
    camera = Camera(K, STRONG)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.9, 0.0, 0.436], [0.0, 1.0, 0.0], [-0.436, 0.0, 0.9]])
    pose[:3, 3] = [-0.45, 0.28, 0.5]
    marker = SimMarker((0.0, 0.0, 0.0), 0.02, kind=kind)
    normal = pose[:3, :3] @ np.array([0.0, 0.0, -1.0])
    predicted = project_image_centroids(camera, pose[:3, 3][None], normal[None], 0.02, kind)[0]
    rendered = rendered_centroid(camera, marker, pose)
    # the distorted conic centre, the simpler model, misses a second-order term here
    ray = disc_image_rays(pose[:3, 3], normal, 0.02)[0] if kind == "disc" else None
    if ray is not None:
        naive = camera.project(np.array([[ray[0], ray[1], 1.0]]))[0]
        print(f"outline centroid off by {np.linalg.norm(predicted - rendered):.4f} px, "
              f"distorted conic centre by {np.linalg.norm(naive - rendered):.4f} px")
        assert np.linalg.norm(naive - rendered) > 0.05
    assert np.linalg.norm(predicted - rendered) < 0.01


def test_without_distortion_the_outline_centroid_is_the_conic_centre() -> None:
    camera = Camera(K, np.zeros(5))
    centre, normal = np.array([0.1, -0.05, 0.45]), np.array([0.5, 0.1, -0.86])
    ray = disc_image_rays(centre, normal, 0.015)[0]
    conic = K[:2, :2] @ ray + K[:2, 2]
    # Green's integrals by the trapezoid rule converge geometrically in the phases: at 16, rounding is what is left
    np.testing.assert_allclose(project_image_centroids(camera, centre[None], normal[None], 0.015, "disc")[0], conic,
                               atol=1e-9)


def _dense_polygon_centroid(camera: Camera, middle: np.ndarray, e1: np.ndarray, e2: np.ndarray, ring: float,
                            vertices: int = 20000) -> np.ndarray:
    """The shoelace centroid of the outline's image sampled at ``vertices`` points: off by O(size^2 / vertices^2),
    ~1e-7 px for the largest blob drawn below."""
    phase = 2 * np.pi * np.arange(vertices) / vertices
    outline = middle + ring * (np.cos(phase)[:, None] * e1 + np.sin(phase)[:, None] * e2)
    u, v = camera.project(outline).T
    u_next, v_next = np.roll(u, -1), np.roll(v, -1)
    cross = u * v_next - u_next * v
    return np.array([((u + u_next) * cross).sum(), ((v + v_next) * cross).sum()]) / (3 * cross.sum())


def test_outline_centroid_is_exact_on_random_lenses_and_poses() -> None:
    """Near, oblique, off-axis discs and spheres through random lenses, against a 20,000-gon: both the compiled
    path and the one for lens models the kernels lack (the same lens written as 12 coefficients)."""
    from mmtrack.camera_kernels import normalize, outline_circles
    from mmtrack.geometry import so3_exp
    from mmtrack.sim.generalization import random_rig

    rng = np.random.default_rng(11)
    for _ in range(40):
        camera = random_rig(rng).left
        width, height = 640, 480
        pixel = np.array([[rng.uniform(0, width), rng.uniform(0, height)]])
        ray = normalize(camera.kernel_intrinsics, camera.kernel_coefficients, pixel)[0]
        centre = np.array([ray[0], ray[1], 1.0]) * rng.uniform(0.25, 3.0)
        normal = so3_exp(rng.normal(0, 0.6, 3)) @ np.array([0.0, 0.0, -1.0])
        normal = normal if normal @ centre < 0 else -normal  # a disc facing the camera
        radius, kind = rng.uniform(0.005, 0.03), ("disc", "sphere")[rng.integers(2)]
        middle, e1, e2, ring = outline_circles(centre[None], normal[None], radius, kind == "sphere")
        expected = _dense_polygon_centroid(camera, middle[0], e1[0], e2[0], ring[0])
        twelve = np.zeros(12)
        twelve[:len(camera.D)] = camera.D
        other_model = Camera(camera.K, twelve)
        assert other_model.kernel_coefficients is None
        for lens in (camera, other_model):
            np.testing.assert_allclose(project_image_centroids(lens, centre[None], normal[None], radius, kind)[0],
                                       expected, atol=1e-5)


def test_shift_vanishes_head_on_and_grows_with_obliquity() -> None:
    from tests.conftest import make_rig

    rig = make_rig()
    markers = np.array([[0.0, 0.0, 0.0]])
    head_on = image_centroid_shift(rig, markers, np.array([0.0, 0.0, -1.0]), 0.015, "disc", np.eye(3),
                                   np.array([0.0, 0.0, 0.5]))[0]
    turned = np.array([[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]])
    oblique = image_centroid_shift(rig, markers, np.array([0.0, 0.0, -1.0]), 0.015, "disc", turned,
                                   np.array([0.1, 0.0, 0.4]))[0]
    assert np.linalg.norm(head_on) < 0.01
    assert np.linalg.norm(oblique) > 0.05  # a 30 mm disc at 0.4 m, 37 degrees: the paper's lens shows 0.18 px


@pytest.mark.parametrize("kind", ["disc", "sphere"])
def test_the_compiled_stereo_shifts_are_the_per_camera_ones(kind: str) -> None:
    """``image_centroid_shift``'s one compiled call against the two cameras' outline centroids, random rigs."""
    from mmtrack.geometry import so3_exp
    from mmtrack.sim.generalization import random_body, random_rig

    rng = np.random.default_rng(7)
    for _ in range(5):
        rig, body = random_rig(rng), random_body(rng, "b", 1)
        R, t = so3_exp(rng.normal(0, 0.4, 3)), np.array([*rng.normal(0, 0.1, 2), rng.uniform(0.4, 2.0)])
        normal, radius = np.asarray(body.normal), body.marker_diameter / 2
        shifts = image_centroid_shift(rig, body.markers, normal, radius, kind, R, t)
        centres = body.markers @ R.T + t
        normals = np.broadcast_to(R @ normal, centres.shape)
        expected_left = project_image_centroids(rig.left, centres, normals, radius, kind) - rig.left.project(centres)
        right_centres = rig.to_right_frame(centres)
        expected_right = project_image_centroids(rig.right, right_centres, normals @ rig.R.T, radius, kind) - \
            rig.right.project(right_centres)
        np.testing.assert_allclose(shifts[0], expected_left, atol=1e-12)
        np.testing.assert_allclose(shifts[1], expected_right, atol=1e-12)
