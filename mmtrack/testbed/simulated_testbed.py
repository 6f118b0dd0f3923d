"""The whole testbed, simulated, for ``mmtrack testbed run --dry-run``: devices, mocap and what the cameras see.

- The servo and the rail are the byte-level doubles on pseudo-terminals (:class:`SimulatedAX12`,
  :class:`SimulatedGrbl`), driven by the real drivers (:class:`AX12Servo`, :class:`GrblRail`).
- Their physical state (the horn's and the carriage's true positions, not what they report) is sampled
  at 200 Hz: the testbed's physical history.
- A simulated Motive on loopback streams the camera assembly's and the plate's mocap frames (M and P)
  from that history at 120 Hz, with OptiTrack's noise; the real NatNet client records it.
- After a trial, its frames are rendered from the same history (:meth:`scenario`).

The geometry is the simulator's (``mmtrack/sim/testbed.py``): the lenses are ``distance_at_zero + x`` from
the plate with the carriage at ``x``, the servo turns the assembly by its angle.
"""

from __future__ import annotations

import bisect
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation

from mmtrack.geometry import se3_inverse
from mmtrack.sim.testbed import (
    T_A_L,
    T_A_M,
    T_B_P,
    T_W_B,
    Motion,
    Scenario,
    assembly_pose,
    plate_body,
)
from mmtrack.testbed.servo import CENTRE_UNITS, RADIANS_PER_UNIT
from mmtrack.testbed.simulated_natnet import SimulatedMotive, SimulatedRigidBody
from mmtrack.testbed.simulated_rail import SimulatedGrbl
from mmtrack.testbed.simulated_servo import SimulatedAX12
from mmtrack.testbed.trials import Devices, Protocol, live_devices

#: OptiTrack's noise on a rigid body, as the simulator's own mocap stream has it
MOCAP_POSITION_NOISE = 0.0002
MOCAP_ROTATION_NOISE = np.deg2rad(0.05)


class SimulatedTestbed:
    """Devices on ptys, a Motive on loopback, and the physical history they share.

    It writes its ports into the protocol's servo, rail and mocap sections, so a protocol file written
    from it drives these doubles through the live path too."""

    SAMPLE_S = 0.005
    REPLY_MARGIN_MS = 200.0

    def __init__(self, protocol: Protocol, seed: int = 0, homing_rate_mm_min: float = 60000.0) -> None:
        rail = protocol.section("rail")
        self.distance_at_zero = float(rail["distance_at_zero"])
        travel_mm = 1e3 * float(rail["travel"][1])
        self.servo_device = SimulatedAX12()
        self.rail_device = SimulatedGrbl(max_travel_mm=travel_mm, homing_rate_mm_min=homing_rate_mm_min)
        self.rng = np.random.default_rng(seed)
        self.history: list[tuple[float, float, float]] = []  # (monotonic t, carriage m, servo rad)
        self.trials_rendered: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sampler = threading.Thread(target=self._sample, name="testbed-physics", daemon=True)
        self._sampler.start()
        mocap = protocol.section("mocap")
        self.camera_body, self.target_body = mocap["camera_body"], mocap["target_body"]
        # the transforms a lab measures once; scoring needs them (trial.yaml carries them)
        mocap["T_M_left"] = (se3_inverse(T_A_M) @ T_A_L).tolist()
        mocap["T_body_P"] = T_B_P.tolist()
        markers = plate_body().markers
        self.motive = SimulatedMotive([
            SimulatedRigidBody(1, self.camera_body, lambda t: self._mocap(t, self._assembly_mocap), markers),
            SimulatedRigidBody(2, self.target_body, lambda t: self._mocap(t, lambda s: T_W_B @ T_B_P), markers),
        ], version=(4, 1, 0, 0), seed=seed).start()
        mocap["server"], mocap["command_port"], mocap["multicast"] = "127.0.0.1", self.motive.port, None
        protocol.section("servo")["port"] = self.servo_device.port
        # the doubles answer from threads of this process, which the renderer and the recorder keep busy
        protocol.section("servo")["reply_margin_ms"] = self.REPLY_MARGIN_MS
        protocol.section("rail")["port"] = self.rail_device.port
        self.protocol = protocol
        self._streaming = threading.Thread(target=self._stream, name="simulated-motive-stream", daemon=True)
        self._streaming.start()

    # --- what the runner talks to ----------------------------------------------------------------
    def devices(self) -> Devices:
        """The real drivers and NatNet client, on the doubles' ports (written into the protocol)."""
        return live_devices(self.protocol)

    def close(self) -> None:
        self._stop.set()
        self.motive.close()
        # joined, not left as daemons: a thread still computing poses while the interpreter shuts down
        # corrupts its heap
        self._streaming.join(timeout=3.0)
        self._sampler.join(timeout=2.0)
        self.servo_device.close()
        self.rail_device.close()

    # --- the physical world ------------------------------------------------------------------------
    def _sample(self) -> None:
        while not self._stop.is_set():
            self._take_sample()
            time.sleep(self.SAMPLE_S)

    def _take_sample(self) -> None:
        with self._lock:  # held throughout: samples go in in time order, stamped when the devices were read
            with self.rail_device._lock:
                self.rail_device._tick()
                carriage = self.rail_device.position / 1e3
            with self.servo_device._lock:
                self.servo_device._tick()
                angle = (self.servo_device._position - CENTRE_UNITS) * RADIANS_PER_UNIT
            self.history.append((time.monotonic(), carriage, angle))

    def state_at(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(distance m, yaw rad) at monotonic times ``t``, interpolated in the physical history.

        A time past the last sample (the sampler thread not scheduled yet on a busy machine) takes a
        sample first, rather than holding the last one."""
        if np.max(t) > self.history[-1][0]:
            self._take_sample()
        times = np.atleast_1d(np.asarray(t, dtype=np.float64))
        with self._lock:
            # only the samples around the times asked for: the history grows at 200 Hz for the whole run, and
            # converting all of it on every mocap frame (240 a second) starved the stream on a slow machine
            # within a few minutes (Motive's frames 12 ms apart instead of 8.3, gaps of 33 ms)
            first = max(bisect.bisect_left(self.history, (float(times.min()),)) - 1, 0)
            last = bisect.bisect_right(self.history, (float(times.max()), np.inf)) + 1
            history = np.array(self.history[first:last])
        carriage = np.interp(times, history[:, 0], history[:, 1])
        return self.distance_at_zero + carriage, np.interp(times, history[:, 0], history[:, 2])

    def _assembly_mocap(self, t: float) -> np.ndarray:
        distance, yaw = self.state_at(t)
        return assembly_pose(float(distance[0]), float(yaw[0])) @ T_A_M

    def _mocap(self, motive_time: float, pose_at) -> tuple[np.ndarray, np.ndarray]:
        T = pose_at(self.motive.stream_start + motive_time)
        noise = Rotation.from_rotvec(self.rng.normal(0.0, MOCAP_ROTATION_NOISE, 3))
        return (T[:3, 3] + self.rng.normal(0.0, MOCAP_POSITION_NOISE, 3),
                (noise * Rotation.from_matrix(T[:3, :3])).as_quat())

    def _stream(self) -> None:
        """Motive streams from the moment a client connects until the testbed closes."""
        while not self._stop.is_set() and not self.motive.connected.wait(timeout=0.1):
            pass
        while not self._stop.is_set():
            try:
                self.motive.stream(1.0, start_frame=self.motive.frames_sent)
            except OSError:
                return  # closed

    def scenario(self, name: str, start: float, frames: int, protocol: Protocol) -> Scenario:
        """The trial as the simulator renders it: its motion is the physical history from ``start``."""
        times = start + np.arange(-2, frames + 3) / protocol.fps
        distance, yaw = self.state_at(times)
        relative = times - start
        motion = Motion(lambda t: float(np.interp(t, relative, distance)), lambda t: float(np.interp(t, relative, yaw)))
        return Scenario(name=name, description="dry run: the simulated testbed's own motion", motion=motion,
                        frames=frames, bodies=[plate_body(name=self.target_body)], fps=protocol.fps,
                        kind="dry-run")
