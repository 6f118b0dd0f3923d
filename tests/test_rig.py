from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from mmtrack.errors import InputFileError
from mmtrack.io.rig_files import load_rig, save_opencv_storage, save_rig, save_ros_camera_info_pair
from mmtrack.rig import Camera
from mmtrack.triangulate import triangulate_pixels
from tests.conftest import make_rig, shared_data

POINTS = np.array([[0.1, -0.05, 0.9], [-0.4, 0.3, 1.8], [0.6, 0.2, 2.2], [0.0, 0.0, 0.5], [-0.9, -0.5, 1.2]])


def assert_same_projections(a, b, tol=1e-6):
    for uv_a, uv_b in zip(a.project(POINTS), b.project(POINTS), strict=True):
        np.testing.assert_allclose(uv_a, uv_b, atol=tol, rtol=0)


def test_rig_yaml_to_opencv_storage_and_back(tmp_path: Path, rig) -> None:
    save_rig(rig, tmp_path / "rig.yaml")
    from_yaml = load_rig(tmp_path / "rig.yaml")
    save_opencv_storage(from_yaml, tmp_path / "stereo.yml")
    from_storage = load_rig(tmp_path / "stereo.yml")
    save_rig(from_storage, tmp_path / "again.yaml")
    again = load_rig(tmp_path / "again.yaml")
    assert again.image_size == rig.image_size
    assert_same_projections(rig, from_storage)
    assert_same_projections(rig, again)


def test_opencv_storage_xml(tmp_path: Path, rig) -> None:
    save_opencv_storage(rig, tmp_path / "stereo.xml")
    assert_same_projections(rig, load_rig(tmp_path / "stereo.xml"))


def test_ros_camera_info_round_trip(tmp_path: Path, rig) -> None:
    save_ros_camera_info_pair(rig, tmp_path / "ros")
    from_ros = load_rig(tmp_path / "ros")
    np.testing.assert_allclose(from_ros.R, rig.R, atol=1e-12)
    np.testing.assert_allclose(from_ros.T, rig.T, atol=1e-12)
    assert_same_projections(rig, from_ros)


def test_project_then_triangulate_recovers_points(rig) -> None:
    uv_left, uv_right = rig.project(POINTS)
    points, error = triangulate_pixels(rig, uv_left, uv_right)
    np.testing.assert_allclose(points, POINTS, atol=1e-9, rtol=0)
    assert error.max() < 1e-6


def test_rectified_points_share_rows_and_give_disparity(rig) -> None:
    uv_left, uv_right = rig.project(POINTS)
    rect_l = rig.rectify_points(uv_left, "left")
    rect_r = rig.rectify_points(uv_right, "right")
    np.testing.assert_allclose(rect_l[:, 1], rect_r[:, 1], atol=1e-6)
    rect = rig.rectification
    depth_rect = (POINTS @ rect.R1.T)[:, 2]
    np.testing.assert_allclose(rect_l[:, 0] - rect_r[:, 0], rect.fx * rect.baseline / depth_rect, rtol=1e-6)


@pytest.mark.parametrize("D", [[-0.29, 0.059, -0.0005, -0.0006, 0.0],  # a strong wide-angle lens
                               [-0.29, 0.059, -0.0005, -0.0006, 0.0, 0.01, 0.002, 0.0]])  # the rational model
def test_undistortion_converges_to_the_image_corners(D) -> None:
    """OpenCV's fixed-point undistortion alone is 0.8 px off near these corners after 200 steps; ours is exact."""
    from mmtrack.rig import Camera

    camera = Camera(np.array([[427.9, 0.0, 654.2], [0.0, 427.0, 424.3], [0.0, 0.0, 1.0]]), np.array(D))
    us, vs = np.meshgrid(np.arange(0, 1280, 7.0), np.arange(0, 800, 7.0))
    uv = np.stack([us.ravel(), vs.ravel()], axis=1)
    xy = camera.normalize(uv)
    back = camera.project(np.hstack([xy, np.ones((len(xy), 1))]))
    assert np.abs(back - uv).max() < 1e-8


def test_fundamental_matrix_on_undistorted_pixels(rig) -> None:
    uv_left, uv_right = rig.project(POINTS)
    ul = np.hstack([rig.left.undistort(uv_left), np.ones((len(POINTS), 1))])
    ur = np.hstack([rig.right.undistort(uv_right), np.ones((len(POINTS), 1))])
    residual = np.einsum("ni,ij,nj->n", ur, rig.fundamental, ul)
    assert np.abs(residual).max() < 1e-9


def test_ps3eye_ros_camera_info_loads(tmp_path: Path) -> None:
    folder = tmp_path / "ps3eye"
    folder.mkdir()
    shutil.copy(shared_data("ir-stereo-ps3eye", "left.yml"), folder / "left.yaml")
    shutil.copy(shared_data("ir-stereo-ps3eye", "right.yml"), folder / "right.yaml")
    rig = load_rig(folder)
    assert rig.image_size == (640, 480)
    # the board had 39 mm squares, so T is in metres; two PS3 Eyes side by side
    assert 0.03 < rig.baseline < 0.5
    assert rig.T[0] < 0
    print(f"ps3eye baseline {rig.baseline:.4f} m")


# --- refusals ---------------------------------------------------------------
def _write(tmp_path: Path, data, name="rig.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def _good() -> dict:
    from mmtrack.io.rig_files import rig_to_dict

    return rig_to_dict(make_rig())


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("T"), "missing key 'T'"),
        (lambda d: d["left"].pop("K"), "missing key 'left.K'"),
        (lambda d: d.__setitem__("R", [[1, 0], [0, 1]]), "R must have shape (3, 3)"),
        (lambda d: d["right"].__setitem__("D", [0.1, 0.2, 0.3]), "right.D must have 4, 5, 8 or 12 values"),
        (lambda d: d["left"]["K"][0].__setitem__(0, float("nan")), "left.K has non-finite values"),
        (lambda d: d.__setitem__("R", [[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "R is not a rotation"),
        (lambda d: d.__setitem__("R", [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]), "R is not a rotation"),
        (lambda d: d.__setitem__("T", [0, 0, 0]), "no baseline"),
        (lambda d: d.__setitem__("image_size", [640]), "image_size"),
        (lambda d: d.__setitem__("T", "far"), "T must be numbers"),
    ],
)
def test_bad_rig_files_are_refused_naming_the_file(tmp_path: Path, mutate, message) -> None:
    data = _good()
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(InputFileError) as info:
        load_rig(path)
    text = str(info.value)
    assert str(path) in text and message in text
    assert "\n" not in text


def test_not_yaml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="not valid YAML"):
        load_rig(_write(tmp_path, "image_size: [640, 480\nleft: {"))
    with pytest.raises(InputFileError, match="no such file"):
        load_rig(tmp_path / "absent.yaml")
    with pytest.raises(InputFileError, match="expected a mapping"):
        load_rig(_write(tmp_path, "- 1\n- 2\n"))


def test_ros_folder_missing_right(tmp_path: Path, rig) -> None:
    save_ros_camera_info_pair(rig, tmp_path)
    (tmp_path / "right.yaml").unlink()
    with pytest.raises(InputFileError, match="right.yaml: no such file"):
        load_rig(tmp_path)


def test_opencv_storage_missing_key(tmp_path: Path, rig) -> None:
    import cv2

    path = tmp_path / "partial.yml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("M1", rig.left.K)
    storage.release()
    with pytest.raises(InputFileError, match="missing key 'D1'"):
        load_rig(path)


@pytest.mark.parametrize("change, expected", [
    (lambda r: dataclasses.replace(r, T=r.T * 1000), "is T in millimetres"),
    (lambda r: dataclasses.replace(r, T=-r.T), "are left and right swapped"),
    (lambda r: dataclasses.replace(r, left=Camera(r.left.K * [[1, 1, 5], [1, 1, 1], [1, 1, 1]], r.left.D)),
     "left principal point"),
    (lambda r: dataclasses.replace(r, right=Camera(r.right.K * [[100, 1, 1], [1, 100, 1], [1, 1, 1]], r.right.D)),
     "right focal length"),
])
def test_an_implausible_rig_gets_one_hint(tmp_path: Path, rig, caplog, change, expected) -> None:
    save_rig(change(rig), tmp_path / "rig.yaml")
    with caplog.at_level("WARNING", logger="mmtrack"):
        load_rig(tmp_path / "rig.yaml")
    assert len(caplog.records) == 1 and expected in caplog.records[0].getMessage()


def test_a_plausible_rig_gets_no_hint(tmp_path: Path, rig, caplog) -> None:
    save_rig(rig, tmp_path / "rig.yaml")
    with caplog.at_level("WARNING", logger="mmtrack"):
        load_rig(tmp_path / "rig.yaml")
    assert caplog.records == []


def test_a_camera_info_with_a_singular_projection_is_refused(tmp_path: Path, rig) -> None:
    save_ros_camera_info_pair(rig, tmp_path)
    info = yaml.safe_load((tmp_path / "right.yaml").read_text())
    info["projection_matrix"]["data"] = [0.0] * 12
    (tmp_path / "right.yaml").write_text(yaml.safe_dump(info))
    with pytest.raises(InputFileError, match="right.yaml: projection_matrix's left 3x3 is singular"):
        load_rig(tmp_path)
