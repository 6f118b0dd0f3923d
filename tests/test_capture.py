"""Live capture without cameras: the capture threads, queues and pairing, fed by a camera double that plays a
recording at its real rate (drops, jitter, a camera that stops, a desync), checked against the offline run."""

from __future__ import annotations

import re
import shutil
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from mmtrack.cli import main
from mmtrack.config import CameraConfig
from mmtrack.errors import SourceError
from mmtrack.io.capture import LiveStereoSource, OpenCVCamera, RecordingCamera, apply_settings
from mmtrack.io.poses import read_pose_csv
from mmtrack.io.sources import StereoFrame, StereoSource, read_stamps
from mmtrack.sim.record import write_recording
from mmtrack.sim.testbed import get_scenario
from mmtrack.tracker import Tracker

FRAMES = 40


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_recording(get_scenario("occlusion"), tmp_path_factory.mktemp("live") / "rec", seed=5, frames=FRAMES,
                           rgb=False)


@pytest.fixture(scope="module")
def frames(recording: Path) -> list[StereoFrame]:
    return list(StereoSource(recording / "left", recording / "right", stamps=recording / "stamps.csv"))


def _cameras(frames: list[StereoFrame], **right_faults) -> tuple[RecordingCamera, RecordingCamera]:
    stamps = [f.t for f in frames]
    start = time.monotonic() + 0.05
    left = RecordingCamera([f.left for f in frames], stamps, name="left", start=start, drop=[7], jitter_s=0.001,
                           seed=1)
    right = RecordingCamera([f.right for f in frames], stamps, name="right", start=start, jitter_s=0.001, seed=2,
                            **right_faults)
    return left, right


def test_live_tracking_matches_the_offline_run_on_the_frames_it_kept(recording: Path, frames) -> None:
    tracker = Tracker.from_files(recording / "rig.yaml", recording / "bodies.yaml")
    list(tracker.track(frames[:3]))  # compiles the kernels before the cameras run, as a live start-up would
    left, right = _cameras(frames, skip=1, stop_after=30)  # right: a frame late (desync), then it stops
    config = CameraConfig(fps=30.0, queue=8)
    source = LiveStereoSource(left, right, config, (640, 480))
    live_tracker = Tracker.from_files(recording / "rig.yaml", recording / "bodies.yaml")
    pairs = []

    def passing():
        for pair in source:
            pairs.append(pair)
            yield pair

    live = list(live_tracker.track(passing()))

    # which recording frame each pair came from: the double hands out its own arrays, so identity tells
    index_of = {id(f.left): k for k, f in enumerate(frames)}
    index_of_right = {id(f.right): k for k, f in enumerate(frames)}
    delivered = [(index_of[id(pair.left)], index_of_right[id(pair.right)], pair.t) for pair in pairs]
    assert all(k_left == k_right for k_left, k_right, _ in delivered), "a pair mixed two frames"
    expected = [k for k in range(1, 31) if k != 7]  # right starts at 1 and stops after 30; left lost 7
    assert [k for k, _, _ in delivered] == expected
    stats = source.stats
    assert stats.pairing.pairs == len(expected)
    assert stats.pairing.unpaired_right == 1  # its frame 7, whose left never came
    assert "stopped delivering after 30 frames" in stats.cameras[1].stopped
    # the live stamps are the double's driver stamps: their differences are the recording's, within the jitter
    times = np.array([t for _, _, t in delivered])
    recorded = np.array([frames[k].t for k in expected])
    assert np.abs(np.diff(times) - np.diff(recorded)).max() < 6 * 0.001

    offline_tracker = Tracker.from_files(recording / "rig.yaml", recording / "bodies.yaml")
    offline = list(offline_tracker.track(
        StereoFrame(i, t, frames[k].left, frames[k].right) for i, (k, _, t) in enumerate(delivered)))
    assert len(live) == len(offline) == len(expected)
    for (_, a), (_, b) in zip(live, offline, strict=True):
        assert [e.body for e in a] == [e.body for e in b]
        for x, y in zip(a, b, strict=True):
            assert x.t == y.t and x.valid == y.valid
            assert np.array_equal(x.position, y.position) and np.array_equal(x.quaternion, y.quaternion)
            assert np.array_equal(x.covariance, y.covariance)
    assert sum(e.valid for _, es in live for e in es) >= len(expected) - 2


def test_a_slow_reader_gets_the_newest_frames_and_the_drops_are_counted(frames) -> None:
    stamps = [f.t for f in frames[:20]]
    start = time.monotonic() + 0.02
    left = RecordingCamera([f.left for f in frames[:20]], stamps, name="left", start=start)
    right = RecordingCamera([f.right for f in frames[:20]], stamps, name="right", start=start)
    source = LiveStereoSource(left, right, CameraConfig(fps=30.0, queue=1), (640, 480))
    got = []
    for pair in source:
        got.append(pair)
        time.sleep(0.1)  # three frame periods: the queue of one overflows
    index_of = {id(f.left): k for k, f in enumerate(frames)}
    kept = [index_of[id(p.left)] for p in got]
    assert kept == sorted(kept) and len(kept) < 12
    dropped = sum(c.dropped for c in source.stats.cameras)
    assert dropped >= 20 - len(kept) - 2  # every frame not kept was dropped (or had no partner)
    assert source.stats.lost == 2 * 20 - 2 * len(kept)


def test_side_by_side_device_is_split_into_halves(frames) -> None:
    joined = [np.hstack([f.left, f.right]) for f in frames[:5]]
    camera = RecordingCamera(joined, [f.t for f in frames[:5]], name="/dev/video0")
    pairs = list(LiveStereoSource(camera, None, CameraConfig(fps=30.0), (640, 480)))
    assert len(pairs) == 5
    for pair, frame in zip(pairs, frames, strict=False):
        assert np.array_equal(pair.left, frame.left) and np.array_equal(pair.right, frame.right)


def test_a_device_of_another_size_is_refused_naming_both(frames) -> None:
    small = [cv2.resize(f.left, (320, 240)) for f in frames[:3]]
    left = RecordingCamera(small, [f.t for f in frames[:3]], name="/dev/video0")
    right = RecordingCamera(small, [f.t for f in frames[:3]], name="/dev/video2")
    with pytest.raises(SourceError, match=r"/dev/video\d delivers 320x240 frames but the rig was calibrated at "
                                          r"640x480"):
        list(LiveStereoSource(left, right, CameraConfig(fps=30.0), (640, 480)))


def test_without_driver_stamps_frames_are_stamped_at_arrival_minus_half_the_exposure(frames) -> None:
    config = CameraConfig(fps=30.0, exposure_us=8000.0)
    start = time.monotonic() + 0.02
    left = RecordingCamera([f.left for f in frames[:6]], [f.t for f in frames[:6]], start=start, driver_stamps=False)
    right = RecordingCamera([f.right for f in frames[:6]], [f.t for f in frames[:6]], start=start,
                            driver_stamps=False)
    pairs = list(LiveStereoSource(left, right, config, (640, 480)))
    assert len(pairs) == 6
    due = np.array([left.time_of(k) for k in range(6)])
    lateness = np.array([p.t for p in pairs]) - (due - 0.004)
    # arrival is after the frame is due (a sleep ends late, never early), by well under a frame period
    assert np.all(lateness >= 0) and np.all(lateness < 0.015)


class FakeCapture:
    """cv2.VideoCapture's property interface, for a camera that ignores some settings."""

    def __init__(self, ignores: set[int]) -> None:
        self.ignores = ignores
        self.values = {cv2.CAP_PROP_FPS: 30.0, cv2.CAP_PROP_EXPOSURE: 3.0, cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
                       cv2.CAP_PROP_GAIN: 0.0, cv2.CAP_PROP_FRAME_WIDTH: 640.0, cv2.CAP_PROP_FRAME_HEIGHT: 480.0}

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return True

    def set(self, prop: int, value: float) -> bool:
        if prop in self.ignores:
            return False
        self.values[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.values.get(prop, 0.0)


def test_settings_are_read_back_and_every_refused_one_named(caplog) -> None:
    config = CameraConfig(fps=60.0, exposure_us=500.0, gain=4.0)
    assert apply_settings(FakeCapture(set()), config, (640, 480)) == []
    refused = apply_settings(FakeCapture({cv2.CAP_PROP_FPS, cv2.CAP_PROP_EXPOSURE}), config, (640, 480))
    assert refused == ["fps 60 (reads 30)", "exposure_us 500 (reads 300)"]
    with caplog.at_level("WARNING", logger="mmtrack"):
        OpenCVCamera("/dev/video4", config, (640, 480),
                     open_capture=lambda *_: FakeCapture({cv2.CAP_PROP_FPS, cv2.CAP_PROP_GAIN}))
    (line,) = [r.getMessage() for r in caplog.records]
    assert line == "/dev/video4: did not accept fps 60 (reads 30), gain 4 (reads 0)"


def test_cli_live_from_a_played_recording_records_what_it_tracked(recording: Path, tmp_path: Path, capsys,
                                                                   caplog) -> None:
    """`mmtrack track --left play:... --record DIR --out -`: CSV on stdout; the recorded folder, tracked offline,
    gives the same poses.

    How many pairs reach the tracker is the host's speed (a slow one drops the newest-but-one frames while the
    tracker starts, as a live camera must): what must hold on any host is that every pair delivered is tracked,
    written and recorded, and the source's own count says how many that is.
    """
    record = tmp_path / "recorded"
    base = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml")]
    assert main([*base, "--left", f"play:{recording / 'left'}", "--right", f"play:{recording / 'right'}",
                 "--record", str(record), "--out", "-"]) == 0
    captured = capsys.readouterr()
    live_csv = tmp_path / "live.csv"
    live_csv.write_text(captured.out)
    assert "frames/s" in captured.err and "frames/s" not in captured.out
    assert main([*base, "--left", str(record / "left"), "--right", str(record / "right"), "--stamps",
                 str(record / "stamps.csv"), "--out", str(tmp_path / "offline.csv")]) == 0
    live, offline = read_pose_csv(live_csv)["plate4"], read_pose_csv(tmp_path / "offline.csv")["plate4"]
    delivered = re.findall(r"(\d+) pairs;", captured.err + caplog.text)
    assert delivered, "the live source reports the pairs it delivered"
    assert len(live) == len(offline) == int(delivered[-1]) >= 5
    np.testing.assert_array_equal(live.t, offline.t)
    np.testing.assert_allclose(live.position, offline.position, rtol=0, atol=1e-12)  # repr() round trip
    assert (record / "rig.yaml").exists()


def test_cli_live_starts_its_publisher_before_the_cameras(recording: Path, tmp_path: Path, monkeypatch) -> None:
    """A publisher takes time to start (DDS: ~0.3 s), and cameras opened before it would queue their first frames
    meanwhile, to be tracked stale or dropped: `mmtrack track` opens it first, then the cameras."""
    import mmtrack.io.capture as capture
    import mmtrack.io.publish as publish

    events: list[str] = []

    class Publisher:
        paths: list[str] = []

        def __init__(self, kind: str) -> None:
            events.append(f"publisher {kind} opened")

        def write(self, estimates) -> None:
            if events[-1] != "written":
                events.append("written")

        def close(self) -> None:
            events.append("publisher closed")

    opening_cameras = capture.open_live

    def open_live(*args, **kwargs):
        events.append("cameras opened")
        return opening_cameras(*args, **kwargs)

    monkeypatch.setattr(publish, "open_publisher", lambda kind, bodies, config: Publisher(kind))
    monkeypatch.setattr(capture, "open_live", open_live)
    base = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml")]
    assert main([*base, "--left", f"play:{recording / 'left'}", "--right", f"play:{recording / 'right'}",
                 "--publish", "ros2", "--out", str(tmp_path / "live.csv")]) == 0
    assert events == ["publisher ros2 opened", "cameras opened", "written", "publisher closed"]
    events.clear()
    assert main([*base, "--left", "/dev/video97", "--right", "/dev/video98", "--publish", "ros2", "--out",
                 str(tmp_path / "failed.csv")]) == 2
    assert events == ["publisher ros2 opened", "cameras opened", "publisher closed"]  # closed on the way out
    assert not (tmp_path / "failed.csv").exists()  # the pose file opens once the cameras have


def test_cli_live_errors(recording: Path, tmp_path: Path, capsys) -> None:
    base = ["track", "--rig", str(recording / "rig.yaml"), "--bodies", str(recording / "bodies.yaml"),
            "--out", str(tmp_path / "p.csv")]
    assert main([*base, "--left", "/dev/video97", "--right", "/dev/video98"]) == 2
    assert "/dev/video97: cannot open the camera" in capsys.readouterr().err
    assert main([*base, "--left", "/dev/video97", "--right", "/dev/video97"]) == 2
    assert "--stereo /dev/video97" in capsys.readouterr().err
    assert main([*base, "--stereo", "/dev/video97", "--left", "x"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main([*base, "--left", "/dev/video97", "--right", "/dev/video98", "--stamps", "s.csv"]) == 2
    assert "stamped when they are captured" in capsys.readouterr().err
    record = tmp_path / "full"
    record.mkdir()
    (record / "x").write_text("")
    assert main([*base, "--left", f"play:{recording / 'left'}", "--right", f"play:{recording / 'right'}",
                 "--record", str(record)]) == 2
    assert "not an empty folder" in capsys.readouterr().err


def test_a_background_recording_writes_every_frame_in_order_and_reports_a_failed_write(frames, tmp_path: Path
                                                                                      ) -> None:
    """``--record`` writes in a thread of its own: the folder is the one written in the caller's thread, and a
    write that fails (here: its folder is gone) is raised, naming the file, when the recording is closed."""
    from mmtrack.errors import MmtrackError
    from mmtrack.io.recording import RecordingWriter

    for background in (False, True):
        with RecordingWriter(tmp_path / f"rec-{background}", background=background) as writer:
            for frame in frames:
                writer.write(frame)
    for side in ("left", "right"):
        names = sorted(p.name for p in (tmp_path / "rec-True" / side).iterdir())
        assert names == sorted(p.name for p in (tmp_path / "rec-False" / side).iterdir()) and len(names) == FRAMES
        for name in names:
            assert np.array_equal(cv2.imread(str(tmp_path / "rec-True" / side / name), -1),
                                  cv2.imread(str(tmp_path / "rec-False" / side / name), -1))
    assert (tmp_path / "rec-True" / "stamps.csv").read_text() == (tmp_path / "rec-False" / "stamps.csv").read_text()

    writer = RecordingWriter(tmp_path / "gone", background=True)
    writer.write(frames[0])
    writer.flush()
    shutil.rmtree(tmp_path / "gone" / "right")
    for frame in frames[1:4]:
        writer.write(frame)
    with pytest.raises(MmtrackError, match=r"gone/right/000001.png: cannot write the image .* the 1 frames before"):
        writer.close()
    assert (tmp_path / "gone" / "stamps.csv").read_text().splitlines()[1:] == [f"0,{frames[0].t!r}"]


def test_config_camera_section_is_validated(tmp_path: Path) -> None:
    from mmtrack.config import load_config
    from mmtrack.errors import ConfigError

    path = tmp_path / "tracker.yaml"
    path.write_text("camera:\n  fourcc: GREYISH\n")
    with pytest.raises(ConfigError, match="camera.fourcc must be a four-character code"):
        load_config(path)
    path.write_text("camera:\n  queue: 0\n")
    with pytest.raises(ConfigError, match="camera.queue must be at least 1"):
        load_config(path)
    path.write_text("camera:\n  fourcc: GREY\n  exposure_us: 250\n")
    assert replace(load_config(path).camera, fourcc="GREY").exposure_us == 250.0


def test_bench_live_tracks_every_pair_the_double_plays() -> None:
    from mmtrack.bench import run_live

    header, latency, stats = run_live(seconds=1.0, publish=False)
    assert "30 fps" in header and "not published" in header
    pairs = int(latency.split(" over ")[1].split()[0])
    assert pairs >= 28 and "(100.0% valid)" in latency  # a drop or two at the start, while the tracker acquires
    assert "p50" in latency and "p99" in latency


def _looped(recording: Path, laps: int, folder: Path) -> Path:
    """The recording's frames ``laps`` times over (hard links), stamps continuing at its period."""
    import os

    stamps = read_stamps(recording / "stamps.csv")
    period = float(stamps[1] - stamps[0])
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True)
        files = sorted((recording / side).iterdir())
        for lap in range(laps):
            for k, path in enumerate(files):
                os.link(path, folder / side / f"{lap * len(files) + k:06d}{path.suffix}")
    count = laps * len(stamps)
    (folder / "stamps.csv").write_text("frame,t\n" + "".join(f"{k},{k * period!r}\n" for k in range(count)))
    for name in ("rig.yaml", "bodies.yaml"):
        shutil.copy(recording / name, folder / name)
    return folder


def test_ctrl_c_ends_a_live_run_with_everything_recorded_kept(recording: Path, tmp_path: Path) -> None:
    """SIGINT mid-run: exit 0 with the summary; the recording and the poses agree frame for frame.

    The cameras play 8 s of frames, so that a slow start on a loaded host cannot let the recording end
    before the signal. The child gets SIGINT's default action back: a runner started in the background
    (``cmd &``) ignores SIGINT, its children inherit that, and the signal would be lost (seen twice)."""
    import signal
    import subprocess
    import sys

    laps = 6
    recording = _looped(recording, laps, tmp_path / "long")
    record, out = tmp_path / "rec", tmp_path / "poses.csv"
    command = [sys.executable, "-m", "mmtrack.cli", "track", "--rig", str(recording / "rig.yaml"), "--bodies",
               str(recording / "bodies.yaml"), "--left", f"play:{recording / 'left'}", "--right",
               f"play:{recording / 'right'}", "--record", str(record), "--out", str(out)]
    run = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until some frames are tracked (the first run may compile kernels)
        if out.exists() and len(out.read_text().splitlines()) > 10:
            break
        time.sleep(0.05)
    run.send_signal(signal.SIGINT)
    stdout, stderr = run.communicate(timeout=30)
    assert run.returncode == 0, stderr
    assert "stopped (Ctrl-C)" in stderr and "frames/s" in stdout
    stamps = (record / "stamps.csv").read_text().splitlines()[1:]
    poses = read_pose_csv(out)["plate4"]
    assert 10 <= len(poses) < laps * FRAMES
    assert len(stamps) - 1 <= len(poses) <= len(stamps)  # at most the frame in flight between the two
    assert len(list((record / "left").iterdir())) >= len(stamps)
    np.testing.assert_array_equal(poses.t[: len(stamps)], [float(row.split(",")[1]) for row in stamps][: len(poses)])
