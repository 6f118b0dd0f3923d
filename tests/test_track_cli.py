"""`mmtrack track` and `mmtrack markers` end to end, on simulated and real recordings."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmtrack.cli import main
from mmtrack.io.poses import CSV_COLUMNS, read_pose_csv, read_tum
from mmtrack.match import sampson_distance
from mmtrack.sim.record import write_recording
from mmtrack.sim.testbed import get_scenario
from tests.conftest import shared_data

PER_FRAME = "smoother: none\n"


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_recording(get_scenario("two-bodies"), tmp_path_factory.mktemp("rec") / "two", seed=3, frames=30,
                           rgb=False)


def track_args(rec: Path, out: Path, *extra: str) -> list[str]:
    return ["track", "--rig", str(rec / "rig.yaml"), "--bodies", str(rec / "bodies.yaml"), "--left", str(rec / "left"),
            "--right", str(rec / "right"), "--stamps", str(rec / "stamps.csv"), "--out", str(out), *extra]


def test_track_per_frame_csv(recording: Path, tmp_path: Path, capsys) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text(PER_FRAME)
    out = tmp_path / "poses.csv"
    assert main(track_args(recording, out, "--config", str(config))) == 0
    summary = capsys.readouterr().out
    assert "30 frames" in summary and "frames/s" in summary and "tracked" in summary
    with out.open() as handle:
        assert next(csv.reader(handle)) == CSV_COLUMNS
    poses, truth = read_pose_csv(out), read_pose_csv(recording / "truth.csv")
    for body in ("plate", "wand"):
        assert len(poses[body]) == 30 and poses[body].valid.all()
        np.testing.assert_allclose(poses[body].t, truth[body].t)
        assert np.abs(poses[body].position - truth[body].position).max() < 0.01
        covariance = poses[body].covariance
        assert covariance.shape == (30, 6, 6) and np.all(np.linalg.eigvalsh(covariance) > 0)


def test_track_tum_one_file_per_body(recording: Path, tmp_path: Path) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text(PER_FRAME)
    assert main(track_args(recording, tmp_path / "poses.tum", "--config", str(config))) == 0
    for body in ("plate", "wand"):
        track = read_tum(tmp_path / f"poses.{body}.tum")
        assert len(track) == 30
    line = (tmp_path / "poses.plate.tum").read_text().splitlines()[0]
    assert len(line.split()) == 8


def test_bad_config_key_is_refused(recording: Path, tmp_path: Path, capsys) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text("detection:\n  treshold: 40\n")
    assert main(track_args(recording, tmp_path / "p.csv", "--config", str(config))) == 2
    err = capsys.readouterr().err
    assert "unknown key 'detection.treshold'" in err and str(config) in err and len(err.splitlines()) == 1


def test_mismatched_image_folders_fail_before_tracking(recording: Path, tmp_path: Path, capsys) -> None:
    right = tmp_path / "right"
    shutil.copytree(recording / "right", right)
    (right / "000029.png").unlink()
    args = track_args(recording, tmp_path / "p.csv")
    args[args.index("--right") + 1] = str(right)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "30 frames" in err and "29" in err and "Traceback" not in err
    assert not (tmp_path / "p.csv").exists()


def test_stamps_must_increase(recording: Path, tmp_path: Path, capsys) -> None:
    stamps = tmp_path / "stamps.csv"
    stamps.write_text("frame,t\n0,0.0\n1,0.5\n2,0.4\n")
    args = track_args(recording, tmp_path / "p.csv")
    args[args.index("--stamps") + 1] = str(stamps)
    assert main(args) == 2
    assert "line 4: time 0.4 does not increase" in capsys.readouterr().err


def test_video_ending_early_keeps_poses_written(recording: Path, tmp_path: Path, capsys) -> None:
    writer_l = cv2.VideoWriter(str(tmp_path / "l.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480), False)
    writer_r = cv2.VideoWriter(str(tmp_path / "r.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480), False)
    for k in range(12):
        image_l = cv2.imread(str(recording / "left" / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE)
        image_r = cv2.imread(str(recording / "right" / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE)
        writer_l.write(image_l)
        if k < 8:
            writer_r.write(image_r)
    writer_l.release()
    writer_r.release()
    config = tmp_path / "tracker.yaml"
    config.write_text(PER_FRAME)
    out = tmp_path / "p.csv"
    args = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"), "--left",
            str(tmp_path / "l.avi"), "--right", str(tmp_path / "r.avi"), "--config", str(config), "--out", str(out)]
    assert main(args) == 2
    assert "ended after 8 frames" in capsys.readouterr().err
    poses = read_pose_csv(out)
    assert len(poses["plate"]) == 8  # nothing tracked before the error is lost


def test_markers_command_on_simulation(recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "markers.csv"
    args = ["markers", "--rig", str(recording / "rig.yaml"), "--left", str(recording / "left"), "--right",
            str(recording / "right"), "--stamps", str(recording / "stamps.csv"), "--out", str(out)]
    assert main(args) == 0
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["t", "frame", "marker", "x", "y", "z", "u_left", "v_left", "u_right", "v_right"]
    per_frame = np.bincount([int(r["frame"]) for r in rows])
    assert np.all(per_frame == 7)  # 3 plate + 4 wand markers


def test_persistent_marker_ids(recording: Path, tmp_path: Path) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text("markers:\n  persistent_ids: true\n")
    out = tmp_path / "markers.csv"
    args = ["markers", "--rig", str(recording / "rig.yaml"), "--left", str(recording / "left"), "--right",
            str(recording / "right"), "--stamps", str(recording / "stamps.csv"), "--config", str(config), "--out",
            str(out)]
    assert main(args) == 0
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    ids = {int(r["marker"]) for r in rows}
    assert ids == set(range(7))  # the same seven markers throughout
    by_id = {}
    for r in rows:
        by_id.setdefault(int(r["marker"]), []).append([float(r["x"]), float(r["y"]), float(r["z"])])
    for positions in by_id.values():
        assert np.abs(np.diff(np.array(positions), axis=0)).max() < 0.03  # each id follows one marker


def test_ps3eye_real_recording(tmp_path: Path) -> None:
    """Real NIR stereo videos: three markers, an imperfect ROS calibration, no ground truth."""
    data = shared_data("ir-stereo-ps3eye")
    rig = tmp_path / "ps3eye"
    rig.mkdir()
    shutil.copy(data / "left.yml", rig / "left.yaml")
    shutil.copy(data / "right.yml", rig / "right.yaml")
    out = tmp_path / "markers.csv"
    proc = subprocess.run([sys.executable, "-m", "mmtrack.cli", "markers", "--rig", str(rig), "--left",
                           str(data / "output_left_new.avi"), "--right", str(data / "output_right_new.avi"),
                           "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    frames = np.array([int(r["frame"]) for r in rows])
    counts = np.bincount(frames, minlength=2509)
    assert len(counts) == 2509
    assert np.mean(counts == 3) >= 0.99
    uv_left = np.array([[float(r["u_left"]), float(r["v_left"])] for r in rows])
    uv_right = np.array([[float(r["u_right"]), float(r["v_right"])] for r in rows])
    F, _ = cv2.findFundamentalMat(uv_left, uv_right, cv2.FM_LMEDS)
    sampson = np.array([sampson_distance(F, uv_left[i : i + 1], uv_right[i : i + 1])[0, 0] for i in range(len(rows))])
    assert np.median(sampson) <= 0.3
    points = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    sides = []
    for frame in np.flatnonzero(counts == 3):
        p = points[frames == frame]
        sides.append(sorted(np.linalg.norm(p[[0, 0, 1]] - p[[1, 2, 2]], axis=1)))
    sides = np.array(sides)
    spread = sides.std(axis=0) / sides.mean(axis=0)
    print(f"3 markers in {np.mean(counts == 3):.4f} of frames; median Sampson {np.median(sampson):.3f} px; "
          f"sides {sides.mean(axis=0).round(4)} m, std/mean {spread.round(4)}")
    assert np.all(spread <= 0.02)


def test_eval_command_against_truth(recording: Path, tmp_path: Path, capsys) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text(PER_FRAME)
    out = tmp_path / "poses.csv"
    assert main(track_args(recording, out, "--config", str(config))) == 0
    capsys.readouterr()
    assert main(["eval", str(out), "--truth", str(recording / "truth.csv"), "--body", "plate"]) == 0
    report = capsys.readouterr().out
    assert "plate: 30 poses matched" in report and "p_rmse" in report and "q_err" in report
    p_rmse_cm = float(report.split("p_rmse")[1].split("cm")[0])
    assert 0 < p_rmse_cm < 0.5  # sub-millimetre tracking in simulation, in centimetres
    # the truth as TUM, shifted by 7 ms on its own clock: --offset auto finds it
    truth = read_pose_csv(recording / "truth.csv")["wand"]
    tum = tmp_path / "truth.tum"
    tum.write_text("".join(f"{t + 0.007} {' '.join(map(str, p))} {' '.join(map(str, q))}\n"
                           for t, p, q in zip(truth.t, truth.position, truth.quaternion, strict=True)))
    assert main(["eval", str(out), "--truth", str(tum), "--body", "wand", "--offset", "auto"]) == 0
    report = capsys.readouterr().out
    offset_ms = float(report.split("clock offset")[1].split("ms")[0])
    # one second of a slow wand with per-frame noise (0.3 mm, 0.3 deg) fixes the offset to ~1.5 ms (1 sigma);
    # the 1 ms check is test_eval.py's, on a longer trajectory
    assert abs(offset_ms - 7.0) < 4.0


def test_eval_bad_inputs(tmp_path: Path, capsys) -> None:
    assert main(["eval", str(tmp_path / "none.csv"), "--truth", str(tmp_path / "t.tum")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_a_frame_of_another_size_is_refused_in_one_line(recording: Path, tmp_path: Path, capsys) -> None:
    """The rig's calibration holds at its image size only: a bigger frame would give poses far off, marked valid."""
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    odd = sorted((rec / "right").iterdir())[12]
    image = cv2.imread(str(odd), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(odd), cv2.resize(image, (1280, 960)))
    out = tmp_path / "poses.csv"
    assert main(track_args(rec, out)) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "right image is 1280x960" in error[0] and "640x480" in error[0]
    poses = read_pose_csv(out)  # what was tracked before the odd frame is kept
    assert 10 <= len(poses["plate"]) <= 12


@pytest.mark.parametrize("fps", ["nan", "inf", "0", "-30"])
def test_a_frame_rate_that_is_not_positive_and_finite_is_refused(recording: Path, tmp_path: Path, capsys,
                                                                 fps: str) -> None:
    args = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--left", str(recording / "left"), "--right", str(recording / "right"), "--fps", fps,
            "--out", str(tmp_path / "poses.csv")]
    assert main(args) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--fps must be a positive finite frame rate" in error[0]


def test_a_cluttered_frame_is_reported_once(recording: Path, tmp_path: Path, capsys) -> None:
    config = tmp_path / "tracker.yaml"
    config.write_text("detection:\n  cluttered_blobs: 4\n")  # the recording has 7 blobs a camera: every frame
    out = tmp_path / "poses.csv"
    assert main(track_args(recording, out, "--config", str(config))) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning:" in line]
    assert len(warnings) == 1 and "candidate blobs (more than detection.cluttered_blobs = 4)" in warnings[0]
    # such frames are measured exactly as the centroid method measures every frame
    config.write_text("detection:\n  method: centroid\n")
    assert main(track_args(recording, tmp_path / "centroid.csv", "--config", str(config))) == 0
    assert (tmp_path / "centroid.csv").read_text() == out.read_text()


def test_a_full_disk_keeps_every_whole_frame_and_says_so_in_one_line(recording: Path, tmp_path: Path) -> None:
    """A file-size limit stands in for a full disk: the writer cuts back to its last whole frame."""
    import resource

    out = tmp_path / "poses.csv"
    limit = 12_000  # bytes: about 20 rows of 46 columns, a few frames of two bodies

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    result = subprocess.run([sys.executable, "-c", "import sys; from mmtrack.cli import main; sys.exit(main())",
                             *track_args(recording, out)], capture_output=True, text=True, preexec_fn=limited,
                            timeout=120)
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()
    assert len(error) == 1 and "cannot write" in error[0] and "frames before are kept whole" in error[0]
    poses = read_pose_csv(out)  # readable: no row cut short
    assert out.stat().st_size <= limit and len(poses["plate"]) == len(poses["wand"]) >= 3


@pytest.mark.parametrize("delay_s", [0.2, 0.5, 0.8])
def test_ctrl_c_while_starting_up_is_one_line(recording: Path, tmp_path: Path, delay_s: float) -> None:
    """SIGINT while the command imports GTSAM and OpenCV or loads its inputs: one line, 130.

    Every delay is before tracking starts (importing GTSAM, OpenCV and numba's kernels takes over a
    second); the first few tens of milliseconds, Python's own start-up before any of our code runs, and
    its finalization after the run, when it restores the default handler, are not ours to handle."""
    import signal
    import time

    command = Path(sys.executable).parent / "mmtrack"  # the installed console script, as a user runs it
    process = subprocess.Popen([str(command), *track_args(recording, tmp_path / "poses.csv")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(delay_s)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130 and stderr.strip().splitlines() == ["interrupted"], stderr


@pytest.mark.parametrize("module", ["argparse", "cv2", "gtsam"])
def test_ctrl_c_inside_an_import_is_one_line(module: str) -> None:
    """The interrupt arrives exactly while ``module`` is imported (an import hook raises it there)."""
    script = f"""
import sys
class Interrupting:
    def find_spec(self, name, path=None, target=None):
        if name == {module!r}:
            raise KeyboardInterrupt
sys.meta_path.insert(0, Interrupting())
sys.argv = ["mmtrack", "bench", "--frames", "5"]
from mmtrack.__main__ import main
sys.exit(main())
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 130 and result.stderr.strip().splitlines() == ["interrupted"], result.stderr


def test_ctrl_c_that_an_extension_swallows_is_still_one_line() -> None:
    """numpy's C core turns a SIGINT while it imports ``datetime`` into ``ImportError: PyCapsule_Import could not
    import module "datetime"``, the KeyboardInterrupt gone from the chain (seen in CI, on a slow host): the
    command's own handler saw the signal, so it is still a Ctrl-C."""
    script = """
import os, signal, sys, time
class Swallowing:
    def find_spec(self, name, path=None, target=None):
        if name == "gtsam":
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)
            except KeyboardInterrupt:
                pass
            raise ImportError('PyCapsule_Import could not import module "datetime"')
sys.meta_path.insert(0, Swallowing())
sys.argv = ["mmtrack", "bench", "--frames", "5"]
from mmtrack.__main__ import main
sys.exit(main())
"""
    import signal

    # Ctrl-C as a terminal delivers it, whatever this run's parent does with it (a CI job in the background
    # ignores SIGINT, and Python then leaves it ignored in the child)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert result.returncode == 130 and result.stderr.strip().splitlines() == ["interrupted"], result.stderr


@pytest.mark.parametrize("entry", ["mmtrack.__main__", "mmtrack.cli"])
def test_ctrl_c_while_an_extension_initializes_is_one_line(entry: str) -> None:
    """pybind11 turns a SIGINT during GTSAM's module initialization into ``ImportError: initialization
    failed`` caused by the KeyboardInterrupt (seen once in CI); that is still a Ctrl-C."""
    script = f"""
import sys
class FailingInit:
    def find_spec(self, name, path=None, target=None):
        if name == "gtsam":
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as interrupt:
                raise ImportError("initialization failed") from interrupt
sys.meta_path.insert(0, FailingInit())
sys.argv = ["mmtrack", "bench", "--frames", "5"]
from {entry} import main
sys.exit(main())
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 130 and result.stderr.strip().splitlines() == ["interrupted"], result.stderr


def test_an_import_error_of_its_own_is_not_called_an_interrupt() -> None:
    from mmtrack.__main__ import is_interrupt

    assert not is_interrupt(ImportError("initialization failed"))
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:
            raise ImportError("initialization failed") from interrupt
    except ImportError as wrapped:
        assert is_interrupt(wrapped)


def test_a_corrupt_png_is_one_line_with_the_decoders_reason(recording: Path, tmp_path: Path) -> None:
    """libpng prints its own error to file descriptor 2; it goes into our line instead of beside it."""
    folder = tmp_path / "left"
    shutil.copytree(recording / "left", folder)
    victim = sorted(folder.iterdir())[4]
    data = bytearray(victim.read_bytes())
    data[200:260] = bytes(b ^ 0x5A for b in data[200:260])  # inside the compressed image data
    victim.write_bytes(bytes(data))
    command = Path(sys.executable).parent / "mmtrack"
    args = [a if a != str(recording / "left") else str(folder) for a in track_args(recording, tmp_path / "p.csv")]
    result = subprocess.run([str(command), *args], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()
    assert len(error) == 1 and f"{victim}: cannot read as an image (libpng error:" in error[0], error


def test_ffmpeg_and_opencv_log_lines_stay_off(recording: Path, tmp_path: Path) -> None:
    """A video cut short makes FFmpeg's decoder complain, a missing camera makes OpenCV warn: only our line."""
    for side in ("left", "right"):
        writer = cv2.VideoWriter(str(tmp_path / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480))
        for path in sorted((recording / side).iterdir()):
            writer.write(cv2.imread(str(path)))
        writer.release()
    whole = (tmp_path / "left.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(whole[: int(len(whole) * 0.8)])
    command = Path(sys.executable).parent / "mmtrack"
    base = [str(command), "track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--out", str(tmp_path / "p.csv")]
    cases = {"cut.avi ended after": ["--left", str(tmp_path / "cut.avi"), "--right", str(tmp_path / "right.avi")],
             "/dev/video63: cannot open the camera": ["--left", "/dev/video63", "--right", "/dev/video62"]}
    verbose = {**os.environ, "OPENCV_LOG_LEVEL": "INFO", "OPENCV_FFMPEG_LOGLEVEL": "16"}
    for expected, inputs in cases.items():
        quiet = subprocess.run([*base, *inputs], capture_output=True, text=True, timeout=120)
        error = quiet.stderr.strip().splitlines()
        assert quiet.returncode == 2 and len(error) == 1 and expected in error[0] and quiet.stdout == "", error
        # the lines are there to keep off (OpenCV writes its INFO level, where FFmpeg's lines go, to stdout)
        control = subprocess.run([*base, *inputs], capture_output=True, text=True, timeout=120, env=verbose)
        assert len((control.stdout + control.stderr).strip().splitlines()) > 1, control.stderr


def test_markers_on_a_full_disk_keep_every_whole_frame(recording: Path, tmp_path: Path) -> None:
    import resource

    out = tmp_path / "markers.csv"
    limit = 4_000  # bytes: a few frames of markers

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    result = subprocess.run([sys.executable, "-c", "import sys; from mmtrack.cli import main; sys.exit(main())",
                             "markers", "--rig", str(recording / "rig.yaml"), "--left", str(recording / "left"),
                             "--right", str(recording / "right"), "--stamps", str(recording / "stamps.csv"),
                             "--out", str(out)],
                            capture_output=True, text=True, preexec_fn=limited, timeout=120)
    assert result.returncode == 2
    error = result.stderr.strip().splitlines()
    assert len(error) == 1 and "cannot write" in error[0] and "frames before are kept whole" in error[0], error
    clean = tmp_path / "clean.csv"
    assert main(["markers", "--rig", str(recording / "rig.yaml"), "--left", str(recording / "left"),
                 "--right", str(recording / "right"), "--stamps", str(recording / "stamps.csv"),
                 "--out", str(clean)]) == 0
    kept, whole = out.read_text(), clean.read_text()
    assert len(kept.splitlines()) > 3 and whole.startswith(kept)
    last_kept, first_lost = kept.splitlines()[-1].split(","), whole[len(kept):].splitlines()[0].split(",")
    assert last_kept[1] != first_lost[1]  # cut between frames, not inside one


def test_the_same_source_for_both_cameras_gets_a_hint(recording: Path, caplog) -> None:
    from mmtrack.io.sources import StereoSource

    with caplog.at_level("WARNING", logger="mmtrack"):
        StereoSource(recording / "left", recording / "left", fps=30.0)
    assert len(caplog.records) == 1 and "left and right are the same source" in caplog.records[0].getMessage()
    caplog.clear()
    with caplog.at_level("WARNING", logger="mmtrack"):
        StereoSource(recording / "left", recording / "right", fps=30.0)
    assert caplog.records == []
