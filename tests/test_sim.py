"""The simulator is our ground truth, so its geometry is checked against exact maths."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmtrack.geometry import se3
from mmtrack.io.motive import read_motive_csv
from mmtrack.io.poses import read_pose_csv
from mmtrack.marker_image import disc_image_rays
from mmtrack.rig import Camera, StereoRig
from mmtrack.sim.nir import NirRenderer, NirSettings
from mmtrack.sim.rays import RayTable
from mmtrack.sim.scene import Scene, SceneBody, SimMarker, transform
from mmtrack.sim.testbed import get_scenario, paper_rig

K = np.array([[286.0, 0.0, 319.5], [0.0, 286.0, 239.5], [0.0, 0.0, 1.0]])
NOISE_FREE = NirSettings(noise_sigma=0.0, background=0.0, gain=120.0)


def disc_image_centroid(K: np.ndarray, centre, normal, radius: float) -> np.ndarray:
    """Pixels of the exact image centroid of a disc under an undistorted camera K."""
    return K[:2, :2] @ disc_image_rays(centre, normal, radius)[0] + K[:2, 2]


def pinhole_rig(D: np.ndarray | None = None) -> StereoRig:
    D = np.zeros(5) if D is None else D
    return StereoRig((640, 480), Camera(K, D), Camera(K, D), np.eye(3), np.array([-0.1, 0.0, 0.0]))


def yaw_pose(yaw: float, position) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return se3(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.asarray(position, float))


def blob_centroids(image: np.ndarray) -> np.ndarray:
    count, labels = cv2.connectedComponents((image > 1e-4).astype(np.uint8))
    out = []
    for label in range(1, count):
        v, u = np.nonzero(labels == label)
        w = image[v, u].astype(np.float64)
        out.append([(u * w).sum() / w.sum(), (v * w).sum() / w.sum()])
    return np.array(out)


def nearest(points: np.ndarray, target: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(points - target, axis=1)))


MARKERS = [SimMarker((-0.07, 0.06, 0.0), 0.015), SimMarker((0.08, 0.045, 0.0), 0.015),
           SimMarker((-0.03, -0.08, 0.0), 0.015)]


# Out to 1.8 m (discs >= 4.7 px wide). Smaller discs add the sampling error of any pixel grid
# ("pixel locking", ~0.02 px at 2.2 m whatever the supersampling), which is physics, not geometry.
@pytest.mark.parametrize("yaw, position", [(0.0, (0.05, 0.0, 0.9)), (0.6, (0.1, 0.05, 0.5)), (-0.9, (-0.3, -0.2, 0.4)),
                                            (0.3, (0.3, 0.2, 1.8))])
def test_disc_centroid_is_the_true_ellipse_centroid(yaw, position) -> None:
    pose = yaw_pose(yaw, position)
    renderer = NirRenderer(pinhole_rig(), NOISE_FREE)
    left, _ = renderer.render_signal(Scene([SceneBody("plate", MARKERS, lambda t: pose)]), 0.0)
    centroids = blob_centroids(left)
    assert len(centroids) == 3
    shifts = []
    for marker in MARKERS:
        centre = transform(pose, marker.centre)
        normal = pose[:3, :3] @ np.array(marker.normal)
        truth = disc_image_centroid(K, centre, normal, marker.radius)
        projected_centre = K[:2, :2] @ (centre[:2] / centre[2]) + K[:2, 2]
        shifts.append(np.linalg.norm(truth - projected_centre))
        assert nearest(centroids, truth) <= 0.02
    # under perspective the ellipse centroid is not the projected disc centre
    print(f"ellipse centroid vs projected centre: {max(shifts):.4f} px")


def test_ellipse_centroid_differs_from_projected_centre_up_close() -> None:
    pose = yaw_pose(0.9, (-0.3, -0.2, 0.4))
    shifts = []
    for marker in MARKERS:
        centre = transform(pose, marker.centre)
        truth = disc_image_centroid(K, centre, pose[:3, :3] @ np.array(marker.normal), marker.radius)
        shifts.append(np.linalg.norm(truth - (K[:2, :2] @ (centre[:2] / centre[2]) + K[:2, 2])))
    # at 0.4 m and 50 deg of tilt the difference is tenths of a pixel: far above our accuracy target
    assert max(shifts) > 0.1


def test_distorted_disc_lands_where_projectpoints_says() -> None:
    D = np.array([-0.05, 0.005, 0.0004, -0.0003, 0.0])
    rig = pinhole_rig(D)
    pose = yaw_pose(0.2, (-0.55, 0.35, 0.8))  # towards the image corner, where distortion is largest
    left, _ = NirRenderer(rig, NOISE_FREE).render_signal(Scene([SceneBody("p", MARKERS, lambda t: pose)]), 0.0)
    centroids = blob_centroids(left)
    for marker in MARKERS:
        centre = transform(pose, marker.centre)
        ray = disc_image_centroid(np.eye(3), centre, pose[:3, :3] @ np.array(marker.normal), marker.radius)
        expected, _ = cv2.projectPoints(np.array([[ray[0], ray[1], 1.0]]), np.zeros(3), np.zeros(3), K, D)
        undistorted_guess = K[:2, :2] @ ray + K[:2, 2]
        assert np.linalg.norm(expected.ravel() - undistorted_guess) > 1.0  # distortion matters here
        assert nearest(centroids, expected.ravel()) <= 0.05


def test_ray_table_interpolation_matches_exact_undistortion() -> None:
    D = np.array([-0.05, 0.005, 0.0004, -0.0003, 0.0])
    camera = Camera(K, D)
    table = RayTable(camera, (640, 480))
    s = 6
    rays = table.subsample_rays(590, 10, 20, 12, s)
    v, u = np.mgrid[0 : 12 * s, 0 : 20 * s]
    uv = np.stack([590 - 0.5 + (u + 0.5) / s, 10 - 0.5 + (v + 0.5) / s], axis=-1).reshape(-1, 2)
    exact = camera.normalize(uv)
    error_px = np.abs(rays.reshape(-1, 2) - exact).max() * K[0, 0]
    assert error_px < 1e-3


def test_motion_blur_centroid_and_length() -> None:
    velocity = np.array([0.8, 0.0, 0.0])  # m/s, lateral
    exposure = 0.02
    base = yaw_pose(0.0, (0.0, 0.0, 1.0))
    marker = [SimMarker((0.0, 0.0, 0.0), 0.015)]

    def moving(t: float) -> np.ndarray:
        T = base.copy()
        T[:3, 3] += velocity * t
        return T

    settings = NirSettings(noise_sigma=0.0, background=0.0, gain=120.0, exposure=exposure, max_time_samples=200,
                           blur_step_px=0.05)
    static = NirSettings(noise_sigma=0.0, background=0.0, gain=120.0, exposure=0.0)
    blurred, _ = NirRenderer(pinhole_rig(), settings).render_signal(Scene([SceneBody("m", marker, moving)]), 0.0)
    still, _ = NirRenderer(pinhole_rig(), static).render_signal(Scene([SceneBody("m", marker, moving)]), 0.0)
    centroid = blob_centroids(blurred)[0]
    truth = disc_image_centroid(K, moving(0.0)[:3, 3], np.array([0, 0, -1.0]), 0.015)
    assert np.linalg.norm(centroid - truth) <= 0.05
    # a box blur of length L adds L^2 / 12 to the variance along the motion
    def variance_u(image):
        v, u = np.nonzero(image > 1e-4)
        w = image[v, u]
        mean = (u * w).sum() / w.sum()
        return ((u - mean) ** 2 * w).sum() / w.sum()

    length = np.sqrt(12 * (variance_u(blurred) - variance_u(still)))
    expected = np.linalg.norm(velocity) * exposure * K[0, 0] / 1.0
    assert abs(length - expected) / expected < 0.03


def test_same_seed_same_bytes_other_seed_other_noise() -> None:
    scenario = get_scenario("clutter")
    scene = scenario.scene()
    rig = paper_rig()
    a = NirRenderer(rig, scenario.nir_settings(), seed=5).render(scene, 0.1, 3)
    b = NirRenderer(rig, scenario.nir_settings(), seed=5).render(scene, 0.1, 3)
    c = NirRenderer(rig, scenario.nir_settings(), seed=6).render(scene, 0.1, 3)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    assert a[0].tobytes() != c[0].tobytes()
    assert a[0].shape == (480, 640, 3)  # the clutter trial renders colour frames


def test_distractors_render() -> None:
    scenario = get_scenario("clutter")
    left, right = NirRenderer(paper_rig(), scenario.nir_settings(), seed=1).render(scenario.scene(), 0.0, 0)
    green = left[:, :, 1].astype(int) - left[:, :, 2].astype(int)
    assert green.max() > 100  # the visible-light source is green-dominant
    # the one-camera blob is only in the left image
    assert left[120, 470].max() > 100 and right[120, 470].max() < 40
    # the sun saturates
    assert left[70, 90].min() == 255


def test_occlusion_hides_markers() -> None:
    scenario = get_scenario("occlusion")
    renderer = NirRenderer(paper_rig(), NOISE_FREE)
    count = [len(blob_centroids(renderer.render_signal(scenario.scene(), float(scenario.times[f]), f)[0]))
             for f in (10, 40, 95)]
    assert count == [4, 3, 0]


def test_apriltag_visible_in_rgb_frame() -> None:
    from mmtrack.eval.apriltag import shared_detector
    from mmtrack.sim.record import render_frames

    frame = next(render_frames(get_scenario("static-d0.90-a+0.00"), rgb=True, frames=1))
    detector = shared_detector("tag36h11", 1, 1.0, True)
    detections = detector.detect(cv2.cvtColor(frame.rgb, cv2.COLOR_BGR2GRAY))
    assert [d.tag_id for d in detections] == [0]


def test_sim_command_writes_a_recording(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    command = [sys.executable, "-m", "mmtrack.cli", "sim", "two-bodies", "--out", str(out), "--frames", "4"]
    proc = subprocess.run(command, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for name in ("rig.yaml", "bodies.yaml", "stamps.csv", "truth.csv", "mocap.csv", "scenario.yaml"):
        assert (out / name).exists()
    assert len(list((out / "left").glob("*.png"))) == 4 == len(list((out / "rgb").glob("*.png")))
    truth = read_pose_csv(out / "truth.csv")
    assert set(truth) == {"plate", "wand"} and len(truth["plate"]) == 4
    take = read_motive_csv(out / "mocap.csv")
    assert take.frame_rate == 120.0 and set(take.rigid_bodies) == {"assembly", "plate", "wand"}
    listing = subprocess.run([sys.executable, "-m", "mmtrack.cli", "sim", "--list"], capture_output=True, text=True)
    names = [line.split()[0] for line in listing.stdout.splitlines()]
    assert names[0].startswith("static") and "two-bodies" in names


def test_sim_shows_progress_on_a_terminal(tmp_path, monkeypatch) -> None:
    import io

    from mmtrack.cli import main

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    terminal = Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    assert main(["sim", "demo", "--out", str(tmp_path / "rec"), "--frames", "20", "--no-rgb"]) == 0
    shown = terminal.getvalue().split("\r")
    assert any("10/20 frames" in s for s in shown) and any("20/20 frames" in s and "~0 s left" in s for s in shown)
