"""Hostile input, generated: mutated rig, bodies, config and stamps files and images through `mmtrack track`.

Every mutation is of the kinds a user's files really suffer (a value turned NaN, infinite, zero, negative,
absurd or of the wrong type; a line lost or doubled; a file cut short or replaced by junk; an image of
another size, depth or colour, black, blank or pure noise). The property: the command either refuses in
one line with status 2 (after at most some warning lines) or runs, and then every pose it marks valid is
where the body truly was, within what its own covariance allows. Hypothesis runs a fixed, derandomized
set of cases, so CI sees the same ones every time; ``MMTRACK_FUZZ_EXAMPLES=N`` hunts N new random ones.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from mmtrack.cli import main
from mmtrack.io.poses import read_pose_csv
from mmtrack.io.sources import read_stamps
from mmtrack.sim.record import write_recording
from mmtrack.sim.testbed import get_scenario

REPOSITORY = Path(__file__).resolve().parents[1]
# MMTRACK_FUZZ_EXAMPLES=5000 explores new random cases instead of CI's fixed ones (a local, longer hunt)
EXPLORE = int(os.environ.get("MMTRACK_FUZZ_EXAMPLES", "0"))
FUZZ = settings(max_examples=EXPLORE or 400, deadline=None, derandomize=not EXPLORE, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
API_FUZZ = settings(FUZZ, max_examples=EXPLORE or 150)

NUMBER = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])")
HOSTILE_VALUES = [".nan", "nan", ".inf", "-.inf", "0", "-1", "1e308", "-1e308", "abc", "null", "[]", "{}", "''"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A short recording with the shipped tracker.yaml beside it: the clean inputs every case mutates."""
    folder = write_recording(get_scenario("occlusion"), tmp_path_factory.mktemp("fuzz") / "rec", seed=4, frames=8,
                             rgb=False)
    shutil.copy(REPOSITORY / "tracker.yaml", folder / "tracker.yaml")
    return folder


def _mutate_text(text: str, data: st.DataObject) -> str:
    kind = data.draw(st.sampled_from(["value", "value", "value", "drop line", "double line", "truncate", "junk",
                                      "empty"]))
    lines = text.splitlines(keepends=True)
    if kind == "value":
        numbers = list(NUMBER.finditer(text))
        match = numbers[data.draw(st.integers(0, len(numbers) - 1))]
        return text[: match.start()] + data.draw(st.sampled_from(HOSTILE_VALUES)) + text[match.end():]
    if kind == "drop line":
        k = data.draw(st.integers(0, len(lines) - 1))
        return "".join(lines[:k] + lines[k + 1:])
    if kind == "double line":
        k = data.draw(st.integers(0, len(lines) - 1))
        return "".join(lines[: k + 1] + lines[k:])
    if kind == "truncate":
        return text[: data.draw(st.integers(0, len(text) - 1))]
    if kind == "junk":
        return data.draw(st.binary(min_size=1, max_size=64)).decode("latin-1")
    return ""


def _mutate_image(image: np.ndarray, data: st.DataObject) -> bytes | np.ndarray:
    """Raw bytes (a file that is not a whole PNG) or an image to write as PNG."""
    kind = data.draw(st.sampled_from(["truncated", "junk", "other size", "16 bit", "colour", "black", "white",
                                      "noise", "transposed"]))
    if kind == "truncated":
        encoded = cv2.imencode(".png", image)[1].tobytes()
        return encoded[: data.draw(st.integers(0, len(encoded) - 1))]
    if kind == "junk":
        return data.draw(st.binary(min_size=0, max_size=256))
    if kind == "other size":
        scale = data.draw(st.sampled_from([0.5, 1.5, 2.0]))
        return cv2.resize(image, None, fx=scale, fy=scale)
    if kind == "16 bit":
        return image.astype(np.uint16) * 257
    if kind == "colour":
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if kind == "black":
        return np.zeros_like(image)
    if kind == "white":
        return np.full_like(image, 255)
    if kind == "noise":
        return np.random.default_rng(data.draw(st.integers(0, 2**31))).integers(0, 256, image.shape, np.uint8)
    return np.ascontiguousarray(image.T)


def _assert_one_line_refusal(stderr: str) -> None:
    lines = stderr.strip().splitlines()
    assert lines and lines[-1].startswith("mmtrack track: error: "), stderr
    assert all(line.startswith("mmtrack: warning: ") for line in lines[:-1]), stderr


def _assert_valid_poses_are_true(out: Path, recording: Path, stamps: Path) -> int:
    """Each valid pose against the truth of its frame, found by its stamp in the stamps file the run was given;
    returns how many there were."""
    truth = read_pose_csv(recording / "truth.csv")
    frame_times = read_stamps(stamps)
    checked = 0
    for body, track in read_pose_csv(out).items():
        if body not in truth:
            continue
        true = truth[body]
        for row in np.flatnonzero(track.valid):
            k = int(np.argmin(np.abs(frame_times - track.t[row])))
            assert abs(frame_times[k] - track.t[row]) < 1e-6, f"{body}: a pose at t={track.t[row]} of no frame"
            error = np.linalg.norm(track.position[row] - true.position[k])
            sigma = np.sqrt(np.trace(track.covariance[row][:3, :3]))
            # 6 sigma of its own covariance, plus 2 mm the simulation's blur and rendering may add
            assert error < 6 * sigma + 0.002, f"{body} frame {k}: valid pose {1e3 * error:.1f} mm off"
            cos = abs(float(np.dot(track.quaternion[row], true.quaternion[k])))
            angle = 2 * np.arccos(min(cos, 1.0))
            angle_sigma = np.sqrt(np.trace(track.covariance[row][3:, 3:]))
            assert angle < 6 * angle_sigma + np.radians(0.5), f"{body} frame {k}: {np.degrees(angle):.2f} deg off"
            checked += 1
    return checked


def _run(args: list[str]) -> tuple[int, str]:
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(args)
    return code, stderr.getvalue()


@FUZZ
@given(data=st.data())
def test_mutated_input_files_are_refused_in_one_line_or_tracked_truly(recording: Path, data) -> None:
    target = data.draw(st.sampled_from(["rig.yaml", "bodies.yaml", "tracker.yaml", "stamps.csv", "image"]))
    with tempfile.TemporaryDirectory() as scratch:
        case = Path(scratch)
        inputs = {name: recording / name for name in ("rig.yaml", "bodies.yaml", "tracker.yaml", "stamps.csv")}
        left = recording / "left"
        if target == "image":
            left = case / "left"
            left.mkdir()
            files = sorted((recording / "left").iterdir())
            victim = data.draw(st.integers(0, len(files) - 1))
            for k, path in enumerate(files):
                if k != victim:
                    (left / path.name).symlink_to(path)
                    continue
                mutated = _mutate_image(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), data)
                if isinstance(mutated, bytes):
                    (left / path.name).write_bytes(mutated)
                else:
                    cv2.imwrite(str(left / path.name), mutated)
        else:
            inputs[target] = case / target
            inputs[target].write_text(_mutate_text((recording / target).read_text(), data), encoding="latin-1")
        out = case / "poses.csv"
        code, stderr = _run(["track", "--rig", str(inputs["rig.yaml"]), "--bodies", str(inputs["bodies.yaml"]),
                             "--config", str(inputs["tracker.yaml"]), "--stamps", str(inputs["stamps.csv"]),
                             "--left", str(left), "--right", str(recording / "right"), "--out", str(out)])
        if code == 2:
            event(f"{target}: refused")
            _assert_one_line_refusal(stderr)
            return
        assert code == 0, stderr
        tracked = _assert_valid_poses_are_true(out, recording, inputs["stamps.csv"])
        event(f"{target}: ran, {'poses checked' if tracked else 'nothing tracked'}")


def _mutate_array(image: np.ndarray, data: st.DataObject) -> object:
    kind = data.draw(st.sampled_from(["float 0-255", "float 0-1", "float with NaN", "int16", "uint16", "bool",
                                      "colour", "four channels", "one channel", "one row", "flat", "empty", "list",
                                      "None", "non-contiguous", "unchanged"]))
    if kind == "float 0-255":
        return image.astype(np.float64)
    if kind == "float 0-1":
        return image.astype(np.float32) / 255.0
    if kind == "float with NaN":
        spoiled = image.astype(np.float64)
        spoiled[data.draw(st.integers(0, image.shape[0] - 1)), :] = np.nan
        return spoiled
    if kind == "int16":
        return image.astype(np.int16) - 128
    if kind == "uint16":
        return image.astype(np.uint16) * 257
    if kind == "bool":
        return image > 128
    if kind == "colour":
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if kind == "four channels":
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGRA)
    if kind == "one channel":
        return image[:, :, None]
    if kind == "one row":
        return image[:1]
    if kind == "flat":
        return image.reshape(-1)
    if kind == "empty":
        return np.zeros((0, 0), np.uint8)
    if kind == "list":
        return image.tolist()
    if kind == "None":
        return None
    if kind == "non-contiguous":
        wide = np.zeros((image.shape[0], 2 * image.shape[1]), np.uint8)
        wide[:, ::2] = image
        return wide[:, ::2]
    return image


@API_FUZZ
@given(data=st.data())
def test_the_api_refuses_a_bad_frame_or_tracks_it_truly(recording: Path, data) -> None:
    """Tracker.process on arrays of the wrong type or shape and on hostile times: a ValueError or MmtrackError
    naming the problem, else valid poses where the body is; never another exception."""
    from mmtrack import Tracker, load_bodies, load_config, load_rig
    from mmtrack.errors import MmtrackError

    rig, bodies = load_rig(recording / "rig.yaml"), load_bodies(recording / "bodies.yaml")
    tracker = Tracker(rig, bodies, load_config(recording / "tracker.yaml"))
    stamps = read_stamps(recording / "stamps.csv")
    truth = read_pose_csv(recording / "truth.csv")
    lefts, rights = (sorted((recording / side).iterdir()) for side in ("left", "right"))
    spoiled = data.draw(st.integers(0, len(stamps) - 1))
    for k, t in enumerate(stamps):
        left = cv2.imread(str(lefts[k]), cv2.IMREAD_UNCHANGED)
        right = cv2.imread(str(rights[k]), cv2.IMREAD_UNCHANGED)
        if k == spoiled:
            side = data.draw(st.sampled_from(["left", "right", "time"]))
            if side == "left":
                left = _mutate_array(left, data)
            elif side == "right":
                right = _mutate_array(right, data)
            else:
                t = data.draw(st.sampled_from([np.nan, np.inf, -np.inf, stamps[max(k - 1, 0)], stamps[0] - 1.0,
                                               t + 1e6, -1e300]))
        try:
            estimates = tracker.process(left, right, t)
        except (ValueError, MmtrackError) as exc:
            assert k == spoiled and str(exc), "a clean frame was refused"
            event(f"refused: {type(exc).__name__}")
            continue
        for estimate in estimates:
            if not estimate.valid or estimate.body not in truth:
                continue
            error = np.linalg.norm(estimate.position - truth[estimate.body].position[k])
            sigma = np.sqrt(np.trace(estimate.covariance[:3, :3]))
            assert error < 6 * sigma + 0.002, f"frame {k} (spoiled {spoiled}): {1e3 * error:.1f} mm off, valid"
