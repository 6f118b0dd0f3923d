"""The paper's trials, run on the testbed: ``mmtrack testbed run PROTOCOL.yaml --out DIR [--dry-run]``.

The protocol (Section V of the paper): a static grid (rail distances x servo angles x repetitions), angular
sweeps (the servo through 40 degrees at 0.05-0.4 rad/s, 1 m from the plate), linear sweeps (the rail
from 0.9 to 2.2 m and back at 10-30 cm/s), as the simulator's trials are. Each trial is a folder of its own::

    <trial>/left/, right/, rgb/   the cameras' frames (PNG), stamps.csv and rgb_stamps.csv beside them
    <trial>/commanded.csv         what the runner asked of the servo and the rail, when (t,device,target,speed)
    <trial>/reported.csv          what they reported, polled while recording (t,device,value,state)
    <trial>/natnet.csv            the OptiTrack rigid bodies, as NatNet streamed them (mmtrack testbed mocap)
    <trial>/rig.yaml, bodies.yaml, trial.yaml   the rig, the target, and what was run (and the frames the
                                  capture queues dropped inside the window, frames_lost)

Every stamp is on this machine's monotonic clock, as the cameras' are. ``mmtrack track`` reads a trial
folder as a recording, and ``mmtrack testbed score DIR`` scores every trial against its ground truth.

``--dry-run`` runs the whole protocol against a simulated testbed: the real servo and rail drivers
talk to the simulated AX-12A and GRBL on pseudo-terminals, the real NatNet client records a simulated
Motive on loopback that reports where the simulated devices physically are, and the cameras' frames
are rendered from that same physical history (after the trial, as the simulator cannot render three
cameras in real time): what the commanded testbed would have seen.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np
import yaml

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.io.files import read_yaml

if TYPE_CHECKING:
    from mmtrack.io.recording import RecordingWriter, WriterThread
    from mmtrack.testbed.natnet import NatNetClient
    from mmtrack.testbed.rail import LinearRail
    from mmtrack.testbed.servo import AX12Servo

#: the paper's protocol (Section V), the defaults of a protocol file
PAPER_PROTOCOL = {
    "fps": 30.0,
    "static": {"distances": [0.9, 1.34, 1.78, 2.23], "angles": [0.0, 0.17, -0.34], "repetitions": 30,
               "frames": 60},
    "angular": {"speeds": [0.05, 0.1, 0.2, 0.4], "sweep_deg": 40.0, "distance": 1.0, "repetitions": 30},
    "linear": {"speeds_cm": [10, 20, 25, 30], "near": 0.9, "far": 2.2, "repetitions": 5},
    "rail": {"port": "/dev/mmtrack-rail", "travel": [0.0, 1.5], "distance_at_zero": 0.75,
             "positioning_speed": 0.2},
    "servo": {"port": "/dev/mmtrack-servo", "id": 1, "positioning_speed": 1.0, "reply_margin_ms": 0.0},
    "cameras": {"left": "/dev/video0", "right": "/dev/video2", "rgb": "/dev/video4", "rig": "rig.yaml",
                "bodies": "bodies.yaml", "config": None},
    "mocap": {"server": "127.0.0.1", "command_port": 1510, "multicast": None, "camera_body": "assembly",
              "target_body": "plate", "T_M_left": None, "T_body_P": None},
}


@dataclass(frozen=True)
class Trial:
    kind: str  # static, angular or linear
    name: str
    repetition: int
    distance: float  # m: where the rail holds (static, angular) or starts (linear)
    angle: float  # rad: where the servo holds (static, linear) or starts (angular)
    end: float  # angular: the servo's last angle; linear: the rail's last distance; static: unused
    speed: float  # rad/s or m/s; static: 0
    frames: int  # static: frames to record; sweeps: 0 (until the motion ends)

    @property
    def folder(self) -> str:
        return f"{self.name}-r{self.repetition + 1:02d}"


@dataclass
class Protocol:
    settings: dict
    source: str = "protocol"

    @property
    def fps(self) -> float:
        return float(self.settings["fps"])

    def section(self, name: str) -> dict:
        return self.settings[name]

    def trials(self) -> list[Trial]:
        static, angular, linear = self.section("static"), self.section("angular"), self.section("linear")
        out = []
        for d in static["distances"]:
            for a in static["angles"]:
                out += [Trial("static", f"static-d{d:.2f}-a{a:+.2f}", r, d, a, 0.0, 0.0, int(static["frames"]))
                        for r in range(int(static["repetitions"]))]
        half = math.radians(angular["sweep_deg"]) / 2
        for w in angular["speeds"]:
            out += [Trial("angular", f"angular-w{w:.2f}", r, angular["distance"], -half, half, w, 0)
                    for r in range(int(angular["repetitions"]))]
        for v in linear["speeds_cm"]:
            out += [Trial("linear", f"linear-v{v:g}", r, linear["near"], 0.0, linear["far"], v / 100.0, 0)
                    for r in range(int(linear["repetitions"]))]
        return out

    def rail_position(self, distance: float) -> float:
        """Carriage position (m) that puts the lenses ``distance`` from the plate."""
        return distance - float(self.section("rail")["distance_at_zero"])


def _merged(defaults: dict, given: dict, path: Path, where: str = "") -> dict:
    out = dict(defaults)
    for key, value in given.items():
        if key not in defaults:
            raise InputFileError(path, f"unknown key '{where}{key}' (known: {', '.join(defaults)})")
        out[key] = _merged(defaults[key], value or {}, path, f"{where}{key}.") if isinstance(defaults[key], dict) \
            else value
    return out


def load_protocol(path: str | Path) -> Protocol:
    """A protocol file: the paper's protocol with what the file changes; every number checked."""
    path = Path(path)
    given = read_yaml(path) or {}
    if not isinstance(given, dict):
        raise InputFileError(path, "expected a mapping (static, angular, linear, rail, servo, cameras, mocap)")
    settings = _merged(PAPER_PROTOCOL, given, path)

    def number(where: str, value, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
                or (positive and value <= 0):
            raise InputFileError(path, f"{where} must be a {'positive ' if positive else ''}number, got {value!r}")
        return float(value)

    number("fps", settings["fps"], positive=True)
    for section, lists in (("static", ("distances", "angles")), ("angular", ("speeds",)), ("linear", ("speeds_cm",))):
        for key in lists:
            values = settings[section][key]
            if not isinstance(values, list) or not values:
                raise InputFileError(path, f"{section}.{key} must be a non-empty list, got {values!r}")
            for v in values:
                number(f"{section}.{key}", v, positive=key != "angles")
        repetitions = settings[section]["repetitions"]
        if isinstance(repetitions, bool) or not isinstance(repetitions, int) or repetitions < 1:
            raise InputFileError(path, f"{section}.repetitions must be a whole number >= 1, got {repetitions!r}")
    for where, value in (("static.frames", settings["static"]["frames"]),
                         ("angular.sweep_deg", settings["angular"]["sweep_deg"]),
                         ("angular.distance", settings["angular"]["distance"]),
                         ("linear.near", settings["linear"]["near"]), ("linear.far", settings["linear"]["far"]),
                         ("rail.positioning_speed", settings["rail"]["positioning_speed"]),
                         ("servo.positioning_speed", settings["servo"]["positioning_speed"])):
        number(where, value, positive=True)
    protocol = Protocol(settings, str(path))
    low, high = (float(v) for v in settings["rail"]["travel"])
    for trial in protocol.trials():
        for distance in (trial.distance, trial.end) if trial.kind == "linear" else (trial.distance,):
            position = protocol.rail_position(distance)
            if not low <= position <= high:
                raise InputFileError(path, f"{trial.name}: {distance:g} m needs the carriage at {position:.3f} m, "
                                           f"outside rail.travel {low:g}-{high:g} m (see rail.distance_at_zero)")
    return protocol


# ------------------------------------------------------------------------------
# what a trial folder records
# ------------------------------------------------------------------------------
class DeviceLog:
    """commanded.csv and reported.csv, flushed row by row."""

    def __init__(self, folder: Path) -> None:
        self._commanded = (folder / "commanded.csv").open("w", newline="", encoding="utf-8")
        self._reported = (folder / "reported.csv").open("w", newline="", encoding="utf-8")
        self._commanded_rows = csv.writer(self._commanded)
        self._reported_rows = csv.writer(self._reported)
        self._commanded_rows.writerow(["t", "device", "target", "speed"])
        self._reported_rows.writerow(["t", "device", "value", "state"])

    def commanded(self, device: str, target: float, speed: float) -> None:
        self._commanded_rows.writerow([repr(time.monotonic()), device, repr(float(target)), repr(float(speed))])
        self._commanded.flush()

    def reported(self, t: float, device: str, value: float, state: str) -> None:
        self._reported_rows.writerow([repr(t), device, repr(float(value)), state])
        self._reported.flush()

    def close(self) -> None:
        self._commanded.close()
        self._reported.close()


@dataclass
class Devices:
    """What a trial drives and hears from: the servo and rail drivers and the NatNet client."""

    servo: AX12Servo
    rail: LinearRail
    natnet: NatNetClient  # started

    def close(self) -> None:
        self.natnet.close()
        self.servo.close()
        self.rail.close()


# ------------------------------------------------------------------------------
# the runner
# ------------------------------------------------------------------------------
@dataclass
class TrialRunner:
    """Runs trials one after another; ``cameras`` records frames for a window of time into a trial folder."""

    protocol: Protocol
    out: Path
    devices: Devices
    cameras: RenderedCameras | LiveCameras  # the dry run's or the rig's
    progress: Callable[[str], None] | None = None
    poll_s: float = 0.02
    done: list[Path] = field(default_factory=list)
    MOCAP_MARGIN_S = 0.1

    def run(self, trials: list[Trial] | None = None) -> list[Path]:
        from mmtrack.testbed.natnet import NatNetRecorder

        trials = self.protocol.trials() if trials is None else trials
        self.out.mkdir(parents=True, exist_ok=True)
        self.devices.rail.home()
        for k, trial in enumerate(trials, start=1):
            folder = self.out / trial.folder
            if folder.exists():
                raise MmtrackError(f"{folder}: exists (a trial is recorded once; give another --out)")
            folder.mkdir(parents=True)
            log = DeviceLog(folder)
            try:
                self._prepare(trial, log)
                recorder = NatNetRecorder(folder / "natnet.csv")
                self.devices.natnet.on_frame(recorder.write)
                try:
                    time.sleep(self.MOCAP_MARGIN_S)  # truth on both sides of the first and the last frame
                    start = time.monotonic()
                    self.cameras.begin(folder, start)
                    self._move(trial, log)
                    end = self.cameras.stop(folder)
                    time.sleep(self.MOCAP_MARGIN_S)
                finally:
                    self.devices.natnet.remove_listener(recorder.write)
                    recorder.close()
                if recorder.error is not None:
                    raise recorder.error
                self.cameras.finish(folder, trial, start, end)
            finally:
                log.close()
            self._write_trial(folder, trial, start, end)
            self.done.append(folder)
            if self.progress is not None:
                lost = ", ".join(f"{n} {camera} frames lost" for camera, n in self.cameras.losses(folder).items() if n)
                self.progress(f"[{k}/{len(trials)}] {trial.folder}: {end - start:.1f} s recorded"
                              + (f" ({lost}: the capture queues were full)" if lost else ""))
        return self.done

    def _prepare(self, trial: Trial, log: DeviceLog) -> None:
        rail_settings, servo_settings = self.protocol.section("rail"), self.protocol.section("servo")
        position = self.protocol.rail_position(trial.distance)
        log.commanded("rail", position, rail_settings["positioning_speed"])
        self.devices.rail.move_to(position, float(rail_settings["positioning_speed"]))
        self.devices.rail.wait(timeout=60.0)
        log.commanded("servo", trial.angle, servo_settings["positioning_speed"])
        self.devices.servo.move_to(trial.angle, float(servo_settings["positioning_speed"]))
        self.devices.servo.wait(timeout=10.0)

    def _poll(self, log: DeviceLog) -> tuple[bool, bool]:
        """One reading of each device; (servo moving, rail moving)."""
        now = time.monotonic()
        angle, moving = self.devices.servo.angle(), self.devices.servo.is_moving()
        log.reported(now, "servo", angle, "moving" if moving else "still")
        status = self.devices.rail.status()
        log.reported(status.t, "rail", status.position, status.state)
        if status.state == "Alarm":
            raise MmtrackError(f"rail: the controller went into alarm at {status.position:.3f} m")
        return moving, status.state != "Idle"

    def _move(self, trial: Trial, log: DeviceLog) -> None:
        if trial.kind == "static":
            until = time.monotonic() + trial.frames / self.protocol.fps
            while time.monotonic() < until:
                self._poll(log)
                time.sleep(self.poll_s)
            return
        if trial.kind == "angular":
            log.commanded("servo", trial.end, trial.speed)
            self.devices.servo.move_to(trial.end, trial.speed)
            self._until_still(trial, log, "servo", abs(trial.end - trial.angle) / trial.speed)
            return
        for distance in (trial.end, trial.distance):  # out and back
            target = self.protocol.rail_position(distance)
            log.commanded("rail", target, trial.speed)
            self.devices.rail.move_to(target, trial.speed)
            self._until_still(trial, log, "rail", abs(trial.end - trial.distance) / trial.speed)

    def _until_still(self, trial: Trial, log: DeviceLog, device: str, duration: float) -> None:
        deadline = time.monotonic() + duration + 5.0
        time.sleep(self.poll_s)  # the device has the command before it is asked whether it moves
        while True:
            servo_moving, rail_moving = self._poll(log)
            if not (servo_moving if device == "servo" else rail_moving):
                return
            if time.monotonic() > deadline:
                raise MmtrackError(f"{trial.folder}: the {device} did not stop within {duration + 5:.0f} s")
            time.sleep(self.poll_s)

    def _write_trial(self, folder: Path, trial: Trial, start: float, end: float) -> None:
        mocap = self.protocol.section("mocap")
        record = {"trial": trial.name, "kind": trial.kind, "repetition": trial.repetition + 1,
                  "distance_m": trial.distance, "angle_rad": trial.angle, "end": trial.end, "speed": trial.speed,
                  "start": start, "end_time": end, "fps": self.protocol.fps,
                  "camera_body": mocap["camera_body"], "target_body": mocap["target_body"],
                  "T_M_left": mocap.get("T_M_left"), "T_body_P": mocap.get("T_body_P"),
                  "frames_lost": self.cameras.losses(folder)}
        (folder / "trial.yaml").write_text(yaml.safe_dump(record, sort_keys=False))


# ------------------------------------------------------------------------------
# cameras
# ------------------------------------------------------------------------------
class LiveCameras:
    """The stereo pair (and the RGB camera) captured in threads; frames inside a trial's window are kept.

    The capture threads only decide which frames are the trial's: PNG encoding (a pair ~20 ms, an RGB frame
    ~30 ms) runs in writer threads, or it would take most of each 30 Hz period and the cameras' newest-wins
    queues would drop frames while it ran. What the queues dropped inside a window is counted
    (:meth:`losses`) and goes into the trial's record.
    """

    def __init__(self, protocol: Protocol, rig, config) -> None:
        from mmtrack.io.capture import CameraStream, RecordingCamera, open_camera, open_live

        cameras = protocol.section("cameras")
        self.rig = rig
        rgb = open_camera(cameras["rgb"], config.camera, rig.image_size) if cameras.get("rgb") else None
        try:
            self.stereo = open_live(cameras["left"], cameras["right"], None, config.camera, rig.image_size)
        except BaseException:
            if rgb is not None:
                rgb.close()
            raise
        left = self.stereo.streams[0].grabber
        if isinstance(rgb, RecordingCamera) and isinstance(left, RecordingCamera):
            rgb.start = left.start  # camera doubles play on one clock, as a rig's cameras run together
        self.rgb = None
        if rgb is not None:
            self.rgb = CameraStream(rgb, config.camera.queue, config.camera.exposure_us * 1e-6, stall_s=2.0)
            self.rgb.start()
        self._writer: RecordingWriter | None = None
        self._rgb_writer: WriterThread | None = None
        self._rgb_folder: Path | None = None
        self._rgb_stamps: TextIO | None = None
        self._rgb_count = 0
        self._window_start = math.inf
        self._lost_at_begin = (0, 0)
        self._losses: dict[Path, dict[str, int]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._stereo_loop, daemon=True)]
        if self.rgb is not None:
            self._threads.append(threading.Thread(target=self._rgb_loop, daemon=True))
        for thread in self._threads:
            thread.start()

    def _stereo_loop(self) -> None:
        for frame in self.stereo:
            if self._stop.is_set():
                return
            with self._lock:
                if self._writer is not None and frame.t >= self._window_start:
                    self._writer.write(frame)  # handed to its thread

    def _rgb_loop(self) -> None:
        assert self.rgb is not None
        for t, image in self.rgb:
            if self._stop.is_set():
                return
            with self._lock:
                if self._rgb_writer is None or t < self._window_start:
                    continue
                assert self._rgb_folder is not None and self._rgb_stamps is not None  # set with the writer
                self._rgb_writer.submit(functools.partial(_write_rgb, self._rgb_folder, self._rgb_stamps,
                                                          self._rgb_count, t, image))
                self._rgb_count += 1

    def _lost(self) -> tuple[int, int]:
        """Pairs and RGB frames lost so far. A pair is lost when one side's queue drops its frame (the
        other side's is then left without a partner) or both do: either way each side counts it once."""
        stats = self.stereo.stats
        sides = [camera.dropped for camera in stats.cameras]
        if len(sides) == 2:
            sides = [sides[0] + stats.pairing.unpaired_left, sides[1] + stats.pairing.unpaired_right]
        return max(sides), (self.rgb.stats.dropped if self.rgb is not None else 0)

    def begin(self, folder: Path, start: float) -> None:
        from mmtrack.io.recording import RecordingWriter, WriterThread

        (folder / "rgb").mkdir()
        stamps = (folder / "rgb_stamps.csv").open("w", encoding="utf-8")
        stamps.write("frame,t\n")
        with self._lock:
            self._writer = RecordingWriter(folder / "frames", self.rig, background=True)
            self._rgb_writer = WriterThread(f"rgb {folder}")
            self._rgb_folder, self._rgb_stamps, self._rgb_count = folder, stamps, 0
            self._window_start = start
            self._lost_at_begin = self._lost()

    def stop(self, folder: Path) -> float:
        """The window closes: frames from now on are not the trial's. Returns when it closed, taken under the
        lock the capture threads hold while they hand a frame over, so every frame kept has a stamp before
        it (a stamp is never later than its frame's arrival). Returns once every kept frame is on disk."""
        with self._lock:
            end = time.monotonic()
            lost = self._lost()
            writer, self._writer = self._writer, None
            rgb_writer, self._rgb_writer, self._rgb_folder = self._rgb_writer, None, None
            stamps, self._rgb_stamps = self._rgb_stamps, None
        assert writer is not None and rgb_writer is not None and stamps is not None, "stop() without begin()"
        self._losses[folder] = {"stereo": lost[0] - self._lost_at_begin[0], "rgb": lost[1] - self._lost_at_begin[1]}
        try:
            writer.close()
            rgb_writer.close()
        finally:
            stamps.close()
        return end

    def losses(self, folder: Path) -> dict[str, int]:
        """Frames the cameras delivered inside the trial's window that their queues dropped (or, for the
        pair, that found no partner)."""
        return self._losses.get(folder, {})

    def finish(self, folder: Path, trial: Trial, start: float, end: float) -> None:
        _lift_recording(folder)

    def close(self) -> None:
        self._stop.set()
        self.stereo.close()
        if self.rgb is not None:
            self.rgb.stop()
        for thread in self._threads:
            thread.join(timeout=3.0)


def _write_rgb(folder: Path, stamps: TextIO, count: int, t: float, image: np.ndarray) -> None:
    """One RGB frame and then its stamp row (flushed): the stamps never name a frame that is not on disk."""
    import cv2

    from mmtrack.io.recording import PNG_FAST

    path = folder / "rgb" / f"{count:06d}.png"
    if not cv2.imwrite(str(path), image, PNG_FAST):
        raise MmtrackError(f"{path}: cannot write the image (disk full?); the {count} RGB frames before are kept")
    stamps.write(f"{count},{t!r}\n")
    stamps.flush()


def _lift_recording(folder: Path) -> None:
    """RecordingWriter writes into a new folder; the trial folder is that recording itself."""
    frames = folder / "frames"
    for item in frames.iterdir():
        item.rename(folder / item.name)
    frames.rmdir()


class RenderedCameras:
    """The dry run's cameras: the trial's frames rendered from the simulated devices' physical history."""

    def __init__(self, testbed, protocol: Protocol, seed: int = 0) -> None:
        self.testbed, self.protocol, self.seed = testbed, protocol, seed

    def begin(self, folder: Path, start: float) -> None:
        pass

    def stop(self, folder: Path) -> float:
        return time.monotonic()

    def losses(self, folder: Path) -> dict[str, int]:
        return {"stereo": 0, "rgb": 0}  # every frame of the window is rendered

    def finish(self, folder: Path, trial: Trial, start: float, end: float) -> None:
        from mmtrack.sim.record import write_stamped_recording

        frames = max(int(math.floor((end - start) * self.protocol.fps)), 1)
        scenario = self.testbed.scenario(trial.folder, start, frames, self.protocol)
        write_stamped_recording(scenario, folder, start, seed=self.seed + 7919 * len(self.testbed.trials_rendered))
        self.testbed.trials_rendered.append(trial.folder)

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------
# scoring
# ------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrialScore:
    """mmtrack on one recorded trial against the trial's own ground truth (NatNet)."""

    folder: str
    kind: str
    frames: int
    matched: int  # valid poses with ground truth beside them
    p_rmse_cm: float
    q_err: float  # the paper's mean arccos|q1.q2|, radians
    clock_offset_ms: float

    def line(self) -> str:
        return (f"{self.folder:28s} {self.kind:8s} {self.matched:4d}/{self.frames:<4d} p_rmse {self.p_rmse_cm:7.3f} cm"
                f"  q_err {self.q_err:.4f} rad  offset {self.clock_offset_ms:+.1f} ms")


def score_trial(folder: str | Path, config=None) -> TrialScore:
    """Track a trial folder and score it against its natnet.csv, through the transforms trial.yaml gives."""
    from mmtrack.bodies import load_bodies
    from mmtrack.config import load_config
    from mmtrack.eval.evaluate import load_tracks
    from mmtrack.eval.experiment import clock_offset_from, result_against_mocap
    from mmtrack.eval.metrics import quaternion_angles
    from mmtrack.geometry import se3_inverse
    from mmtrack.io.rig_files import load_rig
    from mmtrack.io.sources import StereoSource
    from mmtrack.sim.testbed import TESTBED_CONFIG
    from mmtrack.tracker import Tracker

    folder = Path(folder)
    record = read_yaml(folder / "trial.yaml")
    if not isinstance(record, dict) or "kind" not in record:
        raise InputFileError(folder / "trial.yaml", "not a trial record (mmtrack testbed run writes one)")
    transforms = {}
    for key in ("T_M_left", "T_body_P"):
        try:
            transforms[key] = np.asarray(record.get(key), dtype=np.float64).reshape(4, 4)
        except (TypeError, ValueError):
            raise InputFileError(folder / "trial.yaml", f"{key} must be a 4x4 transform (set mocap.{key} in the "
                                                        "protocol: the mocap frames' calibration)") from None
    bodies = load_bodies(folder / "bodies.yaml")
    target = next((b for b in bodies if b.name == record["target_body"]), bodies[0])
    tracker = Tracker(load_rig(folder / "rig.yaml"), bodies, config or load_config(TESTBED_CONFIG))
    tracker.keep_smoothed()
    source = StereoSource(folder / "left", folder / "right", stamps=folder / "stamps.csv")
    rows, smoothed, frames = [], [], 0
    for frame in source:
        frames += 1
        rows += [(e.t, e.position, e.quaternion) for e in tracker.process(frame.left, frame.right, frame.t)
                 if e.body == target.name and e.valid]
        smoothed += [(e.t, e.position, e.quaternion) for e in tracker.smoothed if e.body == target.name]
    smoothed += [(e.t, e.position, e.quaternion) for e in tracker.finish() if e.body == target.name]
    mocap = load_tracks(folder / "natnet.csv")
    for name in (record["camera_body"], record["target_body"]):
        if name not in mocap:
            raise InputFileError(folder / "natnet.csv", f"has no rigid body {name!r} (it has: {', '.join(mocap)})")
    camera_body, target_track = mocap[record["camera_body"]], mocap[record["target_body"]]
    target_track = dataclasses.replace(target_track, body=target.name)  # Motive's name may not be the file's
    T_L_M, T_P_B = se3_inverse(transforms["T_M_left"]), se3_inverse(transforms["T_body_P"])
    # both clocks are this machine's monotonic one: only a dynamic trial can show what offset is left
    offset = 0.0 if record["kind"] == "static" else clock_offset_from(smoothed, camera_body, target_track, T_L_M,
                                                                      T_P_B, default=0.0)
    result = result_against_mocap("mmtrack", rows, frames, camera_body, target_track, T_L_M, T_P_B, offset)
    q_err = float(np.mean(quaternion_angles(result.truth_quaternion, result.quaternion))) if len(result.t) else \
        float("nan")
    return TrialScore(folder.name, record["kind"], frames, len(result.t), 100 * result.p_rmse, q_err, 1e3 * offset)


def live_devices(protocol: Protocol) -> Devices:
    """The servo, rail and Motive the protocol names (the simulated testbed writes its doubles' there)."""
    from mmtrack.testbed.natnet import NatNetClient
    from mmtrack.testbed.rail import GrblRail
    from mmtrack.testbed.servo import AX12Servo

    servo_settings, rail_settings, mocap = (protocol.section(k) for k in ("servo", "rail", "mocap"))
    servo = AX12Servo(servo_settings["port"], int(servo_settings["id"]),
                      reply_margin_ms=float(servo_settings["reply_margin_ms"]))
    servo.open()
    servo.enable(True)
    low, high = (float(v) for v in rail_settings["travel"])
    rail = GrblRail(rail_settings["port"], travel=(low, high))
    natnet = NatNetClient(mocap["server"], int(mocap["command_port"]), mocap["multicast"])
    natnet.start()
    return Devices(servo, rail, natnet)
