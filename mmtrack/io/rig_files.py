"""The rig's files: ours (``rig.yaml``, ``contracts.md``), OpenCV's FileStorage stereo file, and a folder with
a pair of ROS ``camera_info`` files; each read into a validated :class:`~mmtrack.rig.StereoRig` (every bad value
one line naming the file and the key) and written back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from mmtrack.errors import InputFileError, hint
from mmtrack.io.files import read_yaml
from mmtrack.rig import DISTORTION_LENGTHS, Camera, StereoRig


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------
def _as_matrix(path: Path, name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputFileError(path, f"{name} must be numbers of shape {shape}, got {value!r}") from None
    if array.size == int(np.prod(shape)) and array.shape != shape:
        array = array.reshape(shape)  # accept flat row-major lists, as ROS and FileStorage give them
    if array.shape != shape:
        raise InputFileError(path, f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputFileError(path, f"{name} has non-finite values")
    return array


def _as_distortion(path: Path, name: str, value: object) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise InputFileError(path, f"{name} must be a list of numbers, got {value!r}") from None
    if array.size not in DISTORTION_LENGTHS:
        raise InputFileError(path, f"{name} must have 4, 5, 8 or 12 values, got {array.size}")
    if not np.all(np.isfinite(array)):
        raise InputFileError(path, f"{name} has non-finite values")
    if np.abs(array).max(initial=0.0) > MAX_DISTORTION:
        # no lens is that; the polynomial would overflow instead of undistorting
        raise InputFileError(path, f"{name} has a coefficient of {np.abs(array).max():g} (at most {MAX_DISTORTION:g})")
    return array


#: bounds past which a number in a rig file is no calibration (they keep the arithmetic finite, too)
MAX_DISTORTION = 1e4
MAX_PIXELS = 1e7
MAX_BASELINE_M = 1e3


def _as_intrinsics(path: Path, name: str, value: object) -> np.ndarray:
    K = _as_matrix(path, name, value, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputFileError(path, f"{name} is not an intrinsic matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    if np.abs(K).max() > MAX_PIXELS:
        raise InputFileError(path, f"{name} has an entry of {np.abs(K).max():g} px (at most {MAX_PIXELS:g})")
    if abs(K[0, 1]) > 1e-6 * K[0, 0]:
        hint(path, f"{name}[0][1] (skew) is {K[0, 1]:g}: it is ignored, as OpenCV's camera model ignores it")
    return K


def _as_rotation(path: Path, name: str, value: object) -> np.ndarray:
    R = _as_matrix(path, name, value, (3, 3))
    # Files carry ~6 decimals, so allow rounding, then snap to the nearest rotation.
    if np.abs(R).max() > 1.0 + 1e-4 or np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise InputFileError(path, f"{name} is not a rotation matrix (R^T R != I or det(R) != +1)")
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def _as_image_size(path: Path, value: Any) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in value)
        exact = all(float(v) == int(v) for v in value)
    except (TypeError, ValueError, OverflowError):
        raise InputFileError(path, f"image_size must be [width, height], got {value!r}") from None
    if not exact or width <= 0 or height <= 0:
        raise InputFileError(path, f"image_size must be two positive integers, got {value!r}")
    return width, height


def rig_from_arrays(
    path: str | Path, image_size: object, K1: object, D1: object, K2: object, D2: object, R: object, T: object
) -> StereoRig:
    """Validate raw arrays (as read from any file format) and build a :class:`StereoRig`."""
    path = Path(path)
    translation = _as_matrix(path, "T", T, (3,))
    if np.abs(translation).max() > MAX_BASELINE_M:
        raise InputFileError(path, f"T is {np.abs(translation).max():g} m long: no stereo rig's baseline is "
                                   f"(at most {MAX_BASELINE_M:g} m)")
    if np.linalg.norm(translation) < 1e-6:
        raise InputFileError(path, "T is zero: the two cameras have no baseline")
    rig = StereoRig(
        image_size=_as_image_size(path, image_size),
        left=Camera(K=_as_intrinsics(path, "left.K", K1), D=_as_distortion(path, "left.D", D1)),
        right=Camera(K=_as_intrinsics(path, "right.K", K2), D=_as_distortion(path, "right.D", D2)),
        R=_as_rotation(path, "R", R),
        T=translation,
        source=str(path),
    )
    _hint_implausible(path, rig)
    return rig


def _hint_implausible(path: Path, rig: StereoRig) -> None:
    """Warn (one line each) about a rig that is legal but almost certainly not what was meant."""
    baseline = rig.baseline
    if baseline > 2.0:
        hint(path, f"the baseline |T| is {baseline:g} m: rig files are in metres — is T in millimetres?")
    if rig.T[0] > 0 and abs(rig.T[0]) > abs(rig.T[1]):
        hint(path, "T[0] > 0 puts the right camera to the left of the left one: are left and right swapped?")
    width, height = rig.image_size
    for side in ("left", "right"):
        K = rig.camera(side).K
        if not (0 <= K[0, 2] <= width and 0 <= K[1, 2] <= height):
            hint(path, f"{side} principal point ({K[0, 2]:g}, {K[1, 2]:g}) is outside the {width}x{height} image")
        if not (0.1 * width <= K[0, 0] <= 20 * width):
            hint(path, f"{side} focal length {K[0, 0]:g} px is implausible for a {width} px wide image")


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------
def _require(path: Path, mapping: dict, key: str, within: str = "") -> object:
    if key not in mapping:
        raise InputFileError(path, f"missing key '{within}{key}'")
    return mapping[key]


def _is_opencv_storage(path: Path) -> bool:
    if path.suffix.lower() in (".xml", ".json"):
        return True
    try:
        with path.open("rb") as handle:
            head = handle.read(65536)
    except OSError:
        return False
    # OpenCV tags its matrices; older versions also write a "%YAML:1.0" header pyyaml rejects.
    return head.startswith(b"%YAML:") or b"!!opencv-matrix" in head


def load_rig(path: str | Path) -> StereoRig:
    """Load a stereo rig from any of the contract's formats.

    * ``rig.yaml`` (the contract's own format);
    * an OpenCV ``FileStorage`` file with ``M1 D1 M2 D2 R T`` and the image size;
    * a folder holding ROS ``camera_info`` files ``left.yaml`` and ``right.yaml``.
    """
    path = Path(path)
    if path.is_dir():
        return load_ros_camera_info_pair(path)
    if not path.exists():
        raise InputFileError(path, "no such file or folder")
    if _is_opencv_storage(path):
        return load_opencv_storage(path)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise InputFileError(path, "expected a mapping with image_size, left, right, R, T")
    for side in ("left", "right"):
        if not isinstance(_require(path, data, side), dict):
            raise InputFileError(path, f"'{side}' must be a mapping with K and D")
    return rig_from_arrays(
        path,
        _require(path, data, "image_size"),
        _require(path, data["left"], "K", "left."),
        _require(path, data["left"], "D", "left."),
        _require(path, data["right"], "K", "right."),
        _require(path, data["right"], "D", "right."),
        _require(path, data, "R"),
        _require(path, data, "T"),
    )


def _fs_matrix(storage: cv2.FileStorage, key: str) -> np.ndarray | None:
    node = storage.getNode(key)
    if node.empty():
        return None
    if node.isSeq() or node.isMap() and node.mat() is None:
        return np.array([node.at(i).real() for i in range(node.size())])
    mat = node.mat()
    if mat is None:
        return np.array([node.real()])
    return mat


def _opencv_reason(exc: BaseException) -> str:
    """OpenCV's own words on a parse failure, on one line (it chains them as ``error: (-212:...) ... 'why'``)."""
    cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ is not None else exc
    text = " ".join(str(cause).split())
    return text.split("error: ", 1)[-1][:160]


def load_opencv_storage(path: str | Path) -> StereoRig:
    """Load an OpenCV FileStorage stereo file (``M1 D1 M2 D2 R T`` and image size)."""
    path = Path(path)
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        raise InputFileError(path, f"not a readable OpenCV FileStorage file ({_opencv_reason(exc)})") from None
    if not storage.isOpened():
        raise InputFileError(path, "not a readable OpenCV FileStorage file")
    try:
        try:
            values = {key: _fs_matrix(storage, key) for key in ("M1", "D1", "M2", "D2", "R", "T")}
        except (cv2.error, SystemError) as exc:  # a matrix whose rows, cols and data disagree, a cut-off file
            raise InputFileError(path, f"malformed OpenCV matrix ({_opencv_reason(exc)})") from None
        for key, value in values.items():
            if value is None:
                raise InputFileError(path, f"missing key '{key}'")
        size: Any = None
        for key in ("image_size", "imageSize", "size"):
            candidate = _fs_matrix(storage, key)
            if candidate is not None:
                size = candidate.ravel()
                break
        if size is None:
            width, height = storage.getNode("image_width"), storage.getNode("image_height")
            if width.empty() or height.empty():
                raise InputFileError(path, "missing image size (image_width/image_height or image_size)")
            size = [width.real(), height.real()]
    finally:
        storage.release()
    m = {key: value for key, value in values.items() if value is not None}  # every one of them, checked above
    return rig_from_arrays(path, size, m["M1"], m["D1"], m["M2"], m["D2"], m["R"], m["T"].ravel())


def _ros_matrix(path: Path, info: dict, key: str) -> np.ndarray:
    node = _require(path, info, key)
    data = node.get("data") if isinstance(node, dict) else node
    if data is None:
        raise InputFileError(path, f"'{key}' has no data")
    return np.asarray(data, dtype=np.float64)


def load_ros_camera_info_pair(folder: str | Path) -> StereoRig:
    """Load a folder holding ROS ``camera_info`` files ``left.yaml`` and ``right.yaml``.

    ROS stores, per camera, the rectifying rotation ``R_i`` and the rectified
    projection ``P_i = K'_i [I | t_i]``. In rectified frames the right camera is
    the left one shifted by ``t_r`` (``t_l = 0``), so with ``x_rect_i = R_i x_i``::

        x_r = R_r^T (R_l x_l + t_r)   =>   R = R_r^T R_l,  T = R_r^T t_r,
        t_r = P_r[:, :3]^-1 P_r[:, 3].
    """
    folder = Path(folder)
    infos = {}
    for side in ("left", "right"):
        path = folder / f"{side}.yaml"
        if not path.exists():
            raise InputFileError(path, "no such file (a ROS camera_info folder needs left.yaml and right.yaml)")
        info = read_yaml(path)
        if not isinstance(info, dict):
            raise InputFileError(path, "expected a ROS camera_info mapping")
        infos[side] = (path, info)
    arrays = {}
    for side, (path, info) in infos.items():
        size = [_require(path, info, "image_width"), _require(path, info, "image_height")]
        K = _as_intrinsics(path, "camera_matrix", _ros_matrix(path, info, "camera_matrix"))
        D = _as_distortion(path, "distortion_coefficients", _ros_matrix(path, info, "distortion_coefficients"))
        R_rect = _as_rotation(path, "rectification_matrix", _ros_matrix(path, info, "rectification_matrix"))
        P = _as_matrix(path, "projection_matrix", _ros_matrix(path, info, "projection_matrix"), (3, 4))
        arrays[side] = (path, _as_image_size(path, size), K, D, R_rect, P)
    left_path, size_l, K1, D1, R_l, _ = arrays["left"]
    right_path, size_r, K2, D2, R_r, P_r = arrays["right"]
    if size_l != size_r:
        raise InputFileError(right_path, f"image size {size_r} differs from left.yaml's {size_l}")
    if abs(np.linalg.det(P_r[:, :3])) < 1e-9 * max(np.abs(P_r[:, :3]).max(), 1e-12) ** 3:
        raise InputFileError(right_path, "projection_matrix's left 3x3 is singular: no camera projects like that")
    t_r = np.linalg.solve(P_r[:, :3], P_r[:, 3])
    return rig_from_arrays(folder, size_l, K1, D1, K2, D2, R_r.T @ R_l, R_r.T @ t_r)


def _floats(array: np.ndarray) -> list:
    return np.asarray(array, dtype=np.float64).tolist()


def rig_to_dict(rig: StereoRig) -> dict:
    return {
        "image_size": [int(rig.image_size[0]), int(rig.image_size[1])],
        "left": {"K": _floats(rig.left.K), "D": _floats(rig.left.D)},
        "right": {"K": _floats(rig.right.K), "D": _floats(rig.right.D)},
        "R": _floats(rig.R),
        "T": _floats(rig.T),
    }


def save_rig(rig: StereoRig, path: str | Path, comment: str = "") -> None:
    """Write the contract's ``rig.yaml`` (full double precision, so files round-trip exactly)."""
    text = yaml.safe_dump(rig_to_dict(rig), default_flow_style=None, sort_keys=False, width=200)
    header = "".join(f"# {line}\n" for line in comment.splitlines())
    Path(path).write_text(header + text, encoding="utf-8")


def save_opencv_storage(rig: StereoRig, path: str | Path) -> None:
    """Write an OpenCV FileStorage stereo file (``M1 D1 M2 D2 R T``, image size)."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", int(rig.image_size[0]))
    storage.write("image_height", int(rig.image_size[1]))
    storage.write("M1", rig.left.K)
    storage.write("D1", rig.left.D.reshape(1, -1))
    storage.write("M2", rig.right.K)
    storage.write("D2", rig.right.D.reshape(1, -1))
    storage.write("R", rig.R)
    storage.write("T", rig.T.reshape(3, 1))
    storage.release()


def save_ros_camera_info_pair(rig: StereoRig, folder: str | Path) -> None:
    """Write ``left.yaml``/``right.yaml`` as ROS ``camera_calibration`` does."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rect = rig.rectification
    width, height = rig.image_size
    for side, cam, R_rect, P in (("left", rig.left, rect.R1, rect.P1), ("right", rig.right, rect.R2, rect.P2)):
        info = {
            "image_width": int(width),
            "image_height": int(height),
            "camera_name": side,
            "camera_matrix": {"rows": 3, "cols": 3, "data": _floats(cam.K.ravel())},
            "distortion_model": "plumb_bob" if cam.D.size == 5 else "rational_polynomial",
            "distortion_coefficients": {"rows": 1, "cols": int(cam.D.size), "data": _floats(cam.D)},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": _floats(R_rect.ravel())},
            "projection_matrix": {"rows": 3, "cols": 4, "data": _floats(P.ravel())},
        }
        (folder / f"{side}.yaml").write_text(yaml.safe_dump(info, sort_keys=False), encoding="utf-8")
