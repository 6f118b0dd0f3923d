"""The paper's testbed as scenarios: its rig, its plate and its trials.

Frames (all right-handed):

* ``W`` — the mocap's world frame, y up (Motive's default). The rail runs along
  z; the plate stands at the rail's end, its face towards +z.
* ``A`` — the camera assembly, turned about the vertical by the servo (yaw) and
  carried along z by the rail. Its axes are W's at yaw 0.
* ``L`` — the left IR camera (OpenCV: x right, y down, z forward), fixed in A,
  looking along -z_A. The right IR camera is 0.10 m to its right, the RGB
  camera between them.
* ``B`` — the plate (AprilTag convention: origin at the tag centre, x right,
  y down, z into the plate). Head-on, ``T_L_B`` is a pure translation.

Distances are from the lenses to the plate, as the paper's rail reports them.
The servo turns the assembly about an axis ``SERVO_TO_LENS`` behind the lenses.
The mocap tracks two rigid bodies whose frames are *not* L and B: the marker
tree on the assembly (frame ``M``) and the plate's mocap markers (frame ``P``);
the fixed ``T_A_M`` and ``T_B_P`` are what hand–eye calibration recovers on
real data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from mmtrack.bodies import BodyModel
from mmtrack.geometry import se3, se3_inverse
from mmtrack.rig import Camera, StereoRig
from mmtrack.sim.nir import NirSettings
from mmtrack.sim.rgb import TagPlate
from mmtrack.sim.scene import ImageBlob, Scene, SceneBody, SimMarker

FPS = 30.0
IMAGE_SIZE = (640, 480)
BASELINE = 0.10
SERVO_TO_LENS = 0.03
CAMERA_HEIGHT = 1.0
MARKER_DIAMETER = 0.030

#: the paper's plate: three 30 mm discs, asymmetric around a 52 mm tag (edges 125/160/195 mm)
PLATE_MARKERS = np.array([[-0.090, -0.050, 0.0], [0.070, -0.050, 0.0], [0.060, 0.075, 0.0]])
#: a four-marker variant (a fourth disc lower left) for occlusion trials
PLATE4_MARKERS = np.vstack([PLATE_MARKERS, [[-0.075, 0.070, 0.0]]])
#: a second, differently shaped body (a hand-held wand)
WAND_MARKERS = np.array([[0.0, 0.0, 0.0], [0.110, 0.0, 0.0], [0.030, 0.090, 0.0], [0.150, 0.060, 0.0]])

STATIC_DISTANCES = (0.9, 1.34, 1.78, 2.23)
STATIC_YAWS = (0.0, 0.17, -0.34)
ANGULAR_SPEEDS = (0.05, 0.1, 0.2, 0.4)
LINEAR_SPEEDS_CM = (10, 20, 25, 30)


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


#: the testbed's tracker settings (its motion model: a constant-speed rail and servo); hardware/testbed links here
TESTBED_CONFIG = Path(__file__).resolve().parents[1] / "data" / "tracker-testbed.yaml"

#: camera axes in A (and in W at yaw 0): x = x_A, y = -y_A, z = -z_A
_CAMERA_AXES = np.diag([1.0, -1.0, -1.0])
#: plate axes in W, the same flip: seen head-on, B's axes equal the camera's
_PLATE_AXES = np.diag([1.0, -1.0, -1.0])


def paper_rig() -> StereoRig:
    """The paper's ArduCam NIR pair: 640x480, ~100 deg horizontal FOV, 0.10 m baseline.

    Mild barrel distortion and a small relative rotation, as a real pair has;
    ``fx = 286`` puts the distorted image edge at 50 deg off-axis.
    """
    K_left = np.array([[286.0, 0.0, 321.2], [0.0, 286.4, 238.1], [0.0, 0.0, 1.0]])
    K_right = np.array([[285.1, 0.0, 317.6], [0.0, 285.6, 241.3], [0.0, 0.0, 1.0]])
    D_left = np.array([-0.050, 0.0050, 0.0004, -0.0003, 0.0])
    D_right = np.array([-0.048, 0.0046, -0.0002, 0.0005, 0.0])
    R, _ = cv2.Rodrigues(np.array([0.0030, -0.0060, 0.0020]))
    T = -R @ np.array([BASELINE, 0.0008, -0.0005])  # right centre 0.10 m to the left camera's right
    return StereoRig(IMAGE_SIZE, Camera(K_left, D_left), Camera(K_right, D_right), R, T)


def rgb_camera() -> tuple[Camera, np.ndarray]:
    """The RGB camera (same model, unmodified) and its pose in the left frame, T_L_rgb."""
    K = np.array([[286.0, 0.0, 319.5], [0.0, 286.0, 239.5], [0.0, 0.0, 1.0]])
    D = np.array([-0.050, 0.0050, 0.0, 0.0, 0.0])
    return Camera(K, D), se3(np.eye(3), np.array([BASELINE / 2, 0.0, 0.0]))


#: left camera in the assembly frame: 5 cm left of the axis, SERVO_TO_LENS in front of it
T_A_L = se3(_CAMERA_AXES, np.array([-BASELINE / 2, 0.0, -SERVO_TO_LENS]))
#: the assembly's mocap marker tree (frame M), mounted behind the cameras and tilted
T_A_M = se3(cv2.Rodrigues(np.array([0.05, 0.3, -0.02]))[0], np.array([0.012, 0.045, 0.060]))
#: the plate's mocap markers (frame P), on the plate's back
T_B_P = se3(cv2.Rodrigues(np.array([0.0, 0.1, 0.04]))[0], np.array([0.010, -0.020, 0.008]))
#: the plate in the world: at the rail's end, at camera height
T_W_B = se3(_PLATE_AXES, np.array([0.0, CAMERA_HEIGHT, 0.0]))


def assembly_pose(distance: float, yaw: float) -> np.ndarray:
    """T_W_A with the lenses ``distance`` from the plate and the servo at ``yaw``."""
    return se3(_rot_y(yaw), np.array([0.0, CAMERA_HEIGHT, distance + SERVO_TO_LENS]))


def left_from_plate(distance: float, yaw: float) -> np.ndarray:
    """T_L_B for the assembly at (distance, yaw)."""
    return se3_inverse(assembly_pose(distance, yaw) @ T_A_L) @ T_W_B


@dataclass(frozen=True)
class Motion:
    """Rail distance and servo yaw as functions of time."""

    distance: Callable[[float], float]
    yaw: Callable[[float], float]


def static_motion(distance: float, yaw: float) -> Motion:
    return Motion(lambda t: distance, lambda t: yaw)


def angular_motion(speed: float, distance: float = 1.0, sweep: float = np.deg2rad(40.0)) -> Motion:
    """A constant-rate sweep through ``sweep`` centred on head-on."""
    duration = sweep / speed
    return Motion(lambda t: distance, lambda t: -sweep / 2 + speed * float(np.clip(t, 0.0, duration)))


def linear_motion(speed: float, near: float = 0.9, far: float = 2.2) -> Motion:
    """Out from ``near`` to ``far`` and back at a constant ``speed`` (m/s)."""
    leg = (far - near) / speed

    def distance(t: float) -> float:
        t = float(np.clip(t, 0.0, 2 * leg))
        return near + speed * t if t <= leg else far - speed * (t - leg)

    return Motion(distance, lambda t: 0.0)


def plate_markers(markers: np.ndarray = PLATE_MARKERS, diameter: float = MARKER_DIAMETER) -> list[SimMarker]:
    return [SimMarker(tuple(m), diameter / 2) for m in markers]


@dataclass
class Scenario:
    """One trial: what moves how, what else is in view, for how long."""

    name: str
    description: str
    motion: Motion
    frames: int
    bodies: list[BodyModel]
    fps: float = FPS
    #: extra scene content besides the tracked bodies: glints, blobs
    clutter: list[SceneBody] = field(default_factory=list)
    blobs: list[ImageBlob] = field(default_factory=list)
    #: body name -> (frame -> hidden marker indices)
    hidden: dict[str, Callable[[int], set[int]]] = field(default_factory=dict)
    #: body name -> T_B_body, the body's pose relative to the plate frame (moving bodies: a function of t)
    body_offsets: dict[str, Callable[[float], np.ndarray]] = field(default_factory=dict)
    colour: bool = False
    kind: str = "static"
    parameters: dict[str, float] = field(default_factory=dict)

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.frames) / self.fps

    def assembly_at(self, t: float) -> np.ndarray:
        return assembly_pose(self.motion.distance(t), self.motion.yaw(t))

    def left_camera_at(self, t: float) -> np.ndarray:
        """T_W_L."""
        return self.assembly_at(t) @ T_A_L

    def body_pose(self, name: str, t: float) -> np.ndarray:
        """T_L_body at time t (the truth)."""
        offset = self.body_offsets.get(name)
        T_B_body = offset(t) if offset is not None else np.eye(4)
        return se3_inverse(self.left_camera_at(t)) @ T_W_B @ T_B_body

    def world_pose(self, name: str, t: float) -> np.ndarray:
        """T_W_body at time t."""
        offset = self.body_offsets.get(name)
        return T_W_B @ (offset(t) if offset is not None else np.eye(4))

    def scene(self) -> Scene:
        bodies = []
        for model in self.bodies:
            markers = [SimMarker((float(m[0]), float(m[1]), float(m[2])), model.marker_diameter / 2,
                                 kind=model.marker_type, normal=model.normal) for m in model.markers]
            bodies.append(SceneBody(model.name, markers, partial(self.body_pose, model.name),
                                    self.hidden.get(model.name, lambda frame: set())))
        return Scene(bodies + self.clutter, list(self.blobs))

    def nir_settings(self) -> NirSettings:
        return NirSettings(colour=self.colour)

    def tag_plate(self) -> TagPlate:
        return TagPlate(disc_centres=tuple((float(m[0]), float(m[1])) for m in PLATE_MARKERS))


def plate_body(markers: np.ndarray = PLATE_MARKERS, name: str = "plate", body_id: int = 1) -> BodyModel:
    return BodyModel(name=name, id=body_id, markers=markers, marker_diameter=MARKER_DIAMETER)


def _static(distance: float, yaw: float, frames: int = 60) -> Scenario:
    return Scenario(
        name=f"static-d{distance:.2f}-a{yaw:+.2f}",
        description=f"static trial, plate {distance} m away, servo yaw {yaw} rad, 2 s at 30 FPS",
        motion=static_motion(distance, yaw), frames=frames, bodies=[plate_body()], kind="static",
        parameters={"distance": distance, "yaw": yaw},
    )


def _angular(speed: float) -> Scenario:
    frames = int(np.floor(np.deg2rad(40.0) / speed * FPS)) + 1
    return Scenario(
        name=f"angular-w{speed:.2f}",
        description=f"dynamic angular trial, 40 deg sweep at {speed} rad/s, plate 1 m away",
        motion=angular_motion(speed), frames=frames, bodies=[plate_body()], kind="angular",
        parameters={"speed": speed},
    )


def _linear(speed_cm: int) -> Scenario:
    speed = speed_cm / 100.0
    frames = int(np.floor(2 * 1.3 / speed * FPS)) + 1
    return Scenario(
        name=f"linear-v{speed_cm}",
        description=f"dynamic linear trial, rail 0.9 -> 2.2 -> 0.9 m at {speed_cm} cm/s",
        motion=linear_motion(speed), frames=frames, bodies=[plate_body()], kind="linear",
        parameters={"speed": speed},
    )


def _clutter() -> Scenario:
    """The distractors the paper names, around a plate at 1.3 m under a slow sweep."""
    screws = [SimMarker((x, y, 0.0), 0.0025, kind="sphere", reflectivity=4.0)
              for x, y in ((-0.11, -0.11), (0.11, -0.11), (0.11, 0.11), (-0.11, 0.11))]
    scenario = Scenario(
        name="clutter",
        description="plate at 1.3 m, sweeping at 0.1 rad/s, with screw-head glints, a sun blob, "
                    "a green visible light and a blob only the left camera sees (colour frames)",
        motion=angular_motion(0.1, distance=1.3, sweep=np.deg2rad(12.0)), frames=90,
        bodies=[plate_body()], colour=True, kind="clutter",
        blobs=[ImageBlob((90.0, 70.0), 14.0, 600.0), ImageBlob((540.0, 400.0), 2.5, 220.0, green=True),
               ImageBlob((470.0, 120.0), 2.0, 200.0, camera="left")],
    )
    # screw heads hold the plate: they move with it but belong to no body
    scenario.clutter = [SceneBody("screws", screws, lambda t: scenario.body_pose("plate", t))]
    return scenario


def _occlusion() -> Scenario:
    """A four-marker plate: one marker hidden for 1 s, then the whole body for 10 frames."""

    def hidden(frame: int) -> set[int]:
        if 30 <= frame < 60:
            return {2}
        if 90 <= frame < 100:
            return {0, 1, 2, 3}
        return set()

    return Scenario(
        name="occlusion",
        description="four-marker plate at 1.2 m, sweeping at 0.1 rad/s: marker 2 hidden frames 30-59, "
                    "whole body hidden frames 90-99",
        motion=angular_motion(0.1, distance=1.2, sweep=np.deg2rad(20.0)), frames=150,
        bodies=[plate_body(PLATE4_MARKERS, "plate4")], hidden={"plate4": hidden}, kind="occlusion",
    )


def _two_bodies() -> Scenario:
    """The plate and a wand waved in front of it."""

    def wand(t: float) -> np.ndarray:
        angle = 0.4 * np.sin(2 * np.pi * 0.25 * t)
        R = cv2.Rodrigues(np.array([0.2 * angle, angle, 0.1]))[0]
        return se3(R, np.array([-0.25 + 0.08 * np.sin(2 * np.pi * 0.2 * t), 0.05, -0.30]))

    return Scenario(
        name="two-bodies",
        description="plate at 1.5 m and a four-marker wand moving 0.3 m in front of it",
        motion=static_motion(1.5, 0.05), frames=120,
        bodies=[plate_body(), BodyModel("wand", 2, WAND_MARKERS, MARKER_DIAMETER)],
        body_offsets={"wand": wand}, kind="two-bodies",
    )


def wander_scenario(seed: int = 0, duration: float = 3.0, acceleration_noise: float = 0.05,
                    angular_acceleration_noise: float = 0.1, distance: float = 1.4) -> Scenario:
    """A four-marker plate moving as exactly the smoother's motion model says: white noise on acceleration.

    The left camera's pose in the plate frame, ``X = T_body_left``, follows
    ``dX/dt = X [xi]`` with the twist ``xi`` (angular, linear; X's own frame) a
    random walk of power spectral density ``q``, integrated at 1 kHz. With the
    smoother configured with the same ``q`` its covariance must be honest: this
    is the scenario the NEES check uses.
    """
    import gtsam

    rng = np.random.default_rng(np.random.SeedSequence([seed, 77]))
    step = 1e-3
    q = np.array([angular_acceleration_noise**2] * 3 + [acceleration_noise**2] * 3)
    X = gtsam.Pose3(left_from_plate(distance, 0.0)).inverse()
    twist = np.zeros(6)
    samples = [X.matrix()]
    for _ in range(int(np.ceil((duration + 0.1) / step))):
        X = X.compose(gtsam.Pose3.Expmap(twist * step))
        twist = twist + np.sqrt(q * step) * rng.standard_normal(6)
        samples.append(X.matrix())
    table = np.array(samples)

    def offset(t: float) -> np.ndarray:
        # the plate relative to its rest pose: T_B_body = T_B_L(rest) T_L_body(t)
        k = int(np.clip(np.floor(t / step), 0, len(table) - 2))
        T_body_left = table[k].copy() if t <= 0 else table[k] + (t / step - k) * (table[k + 1] - table[k])
        u, _, vt = np.linalg.svd(T_body_left[:3, :3])  # linear interpolation of 1 ms neighbours, re-orthonormalised
        T_body_left[:3, :3] = u @ vt
        return se3_inverse(left_from_plate(distance, 0.0)) @ se3_inverse(T_body_left)

    return Scenario(
        name="wander", description=f"four-marker plate wandering as white noise on acceleration (seed {seed})",
        motion=static_motion(distance, 0.0), frames=int(duration * FPS), bodies=[plate_body(PLATE4_MARKERS, "plate4")],
        body_offsets={"plate4": offset}, kind="wander",
        parameters={"acceleration_noise": acceleration_noise, "angular_acceleration_noise": angular_acceleration_noise},
    )


def _demo() -> Scenario:
    return Scenario(
        name="demo",
        description="a short mixed trial: the rail moves 1.0 -> 1.6 m at 20 cm/s while the servo sweeps",
        motion=Motion(lambda t: 1.0 + 0.2 * float(np.clip(t, 0, 3)), lambda t: -0.15 + 0.1 * float(np.clip(t, 0, 3))),
        frames=90, bodies=[plate_body(PLATE4_MARKERS, "plate4")], kind="demo",
    )


def scenarios() -> dict[str, Callable[[], Scenario]]:
    """Every scenario by name, the paper's static trials first."""
    table: dict[str, Callable[[], Scenario]] = {}
    for d in STATIC_DISTANCES:
        for a in STATIC_YAWS:
            table[_static(d, a).name] = partial(_static, d, a)
    for w in ANGULAR_SPEEDS:
        table[_angular(w).name] = partial(_angular, w)
    for v in LINEAR_SPEEDS_CM:
        table[_linear(v).name] = partial(_linear, v)
    for factory in (_clutter, _occlusion, _two_bodies, _demo):
        table[factory().name] = factory
    return table


def get_scenario(name: str) -> Scenario:
    from mmtrack.errors import MmtrackError

    table = scenarios()
    if name not in table:
        raise MmtrackError(f"unknown scenario {name!r}; 'mmtrack sim --list' lists them")
    return table[name]()
