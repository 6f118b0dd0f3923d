"""Render a scenario into frames in memory, or into a recording folder.

A recording folder is what ``mmtrack track`` reads per the contract::

    left/ right/ rgb/      PNG frames, 000000.png ...
    stamps.csv             frame,t (mid-exposure seconds)
    rig.yaml bodies.yaml   the rig and the bodies
    truth.csv              t,body,x,y,z,qx,qy,qz,qw: exact T_left_body at each stamp
    mocap.csv              the 120 Hz ground truth as the paper's OptiTrack gives it (Motive layout)
    scenario.yaml          what was simulated, the mocap's clock offset and its fixed frames
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from mmtrack.bodies import BodyModel, save_bodies
from mmtrack.geometry import quaternions_xyzw, se3_inverse
from mmtrack.io.motive import write_motive_csv
from mmtrack.io.poses import write_truth_csv
from mmtrack.io.rig_files import save_rig
from mmtrack.rig import StereoRig
from mmtrack.sim.nir import NirRenderer, NirSettings
from mmtrack.sim.rgb import RgbRenderer
from mmtrack.sim.scene import Scene
from mmtrack.sim.testbed import T_A_L, T_A_M, T_B_P, Scenario, paper_rig, rgb_camera

MOCAP_RATE = 120.0


@dataclass(frozen=True)
class SimFrame:
    index: int
    t: float
    left: np.ndarray
    right: np.ndarray
    truth: dict[str, np.ndarray]  # body -> T_left_body (4x4) at mid-exposure
    rgb: np.ndarray | None = None


def pose_to_xyzw(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return T[:3, 3].copy(), quaternions_xyzw(T[:3, :3])


class RenderableScene(Protocol):
    """What :func:`render_frames` needs of a scenario: the testbed's :class:`Scenario` or a generated scene."""

    frames: int
    bodies: list[BodyModel]

    @property
    def times(self) -> np.ndarray: ...

    def nir_settings(self) -> NirSettings: ...

    def scene(self) -> Scene: ...

    def body_pose(self, name: str, t: float) -> np.ndarray: ...


def render_frames(scenario: RenderableScene, rig: StereoRig | None = None, seed: int = 0, frames: int | None = None,
                  rgb: bool = False) -> Iterator[SimFrame]:
    """Yield the scenario's frames (NIR pair, optional RGB) with the exact truth."""
    rig = rig or paper_rig()
    renderer = NirRenderer(rig, scenario.nir_settings(), seed=seed)
    scene = scenario.scene()
    rgb_renderer = None
    if rgb:
        if not isinstance(scenario, Scenario):
            raise TypeError("RGB frames are rendered for the testbed's scenarios (the AprilTag on their plate)")
        camera, T_L_rgb = rgb_camera()
        rgb_renderer = RgbRenderer(camera, rig.image_size, scenario.tag_plate(), seed=seed)
        T_rgb_L = se3_inverse(T_L_rgb)
        # the AprilTag sits on the plate (the first body whose name starts with "plate")
        tag_body = next((b.name for b in scenario.bodies if b.name.startswith("plate")), scenario.bodies[0].name)
    count = scenario.frames if frames is None else min(frames, scenario.frames)
    for index, t in enumerate(scenario.times[:count]):
        left, right = renderer.render(scene, float(t), index)
        truth = {body.name: scenario.body_pose(body.name, float(t)) for body in scenario.bodies}
        image = None
        if rgb_renderer is not None:
            image = rgb_renderer.render(lambda tk: T_rgb_L @ scenario.body_pose(tag_body, tk), float(t), index)
        yield SimFrame(index, float(t), left, right, truth, image)


def _write_frames(scenario: Scenario, out: Path, seed: int, frames: int | None, rgb: bool, start: float,
                  progress: Callable[[int], None] | None) -> int:
    """rig.yaml, bodies.yaml, the rendered left/, right/ (and rgb/) PNGs, stamps.csv (from ``start``) and
    truth.csv (the exact truth at each frame's stamp); returns the frames written."""
    for sub in ("left", "right", "rgb") if rgb else ("left", "right"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rig = paper_rig()
    save_rig(rig, out / "rig.yaml", comment=f"simulated paper rig (scenario {scenario.name})")
    save_bodies(scenario.bodies, out / "bodies.yaml")
    truth_rows, stamps = [], []
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    for frame in render_frames(scenario, rig, seed=seed, frames=frames, rgb=rgb):
        name = f"{frame.index:06d}.png"
        cv2.imwrite(str(out / "left" / name), frame.left, png)
        cv2.imwrite(str(out / "right" / name), frame.right, png)
        if frame.rgb is not None:
            cv2.imwrite(str(out / "rgb" / name), frame.rgb, png)
        stamps.append((frame.index, start + frame.t))
        for body, T in frame.truth.items():
            truth_rows.append((start + frame.t, body, *pose_to_xyzw(T)))
        if progress is not None:
            progress(len(stamps))
    (out / "stamps.csv").write_text("frame,t\n" + "".join(f"{i},{t!r}\n" for i, t in stamps))
    write_truth_csv(out / "truth.csv", truth_rows)
    return len(stamps)


def write_stamped_recording(scenario: Scenario, out: str | Path, start: float, seed: int = 0) -> Path:
    """The scenario's frames as a recording whose stamps begin at ``start`` (a live clock, not zero):
    left/, right/, rgb/ (with rgb_stamps.csv), stamps.csv, truth.csv (the exact truth), rig.yaml and
    bodies.yaml. The testbed's dry run records its trials with it."""
    out = Path(out)
    _write_frames(scenario, out, seed, None, True, start, None)
    # the simulated RGB camera exposes with the pair
    (out / "rgb_stamps.csv").write_text((out / "stamps.csv").read_text())
    return out


MocapStreams = dict[str, tuple[np.ndarray, np.ndarray]]
#: the simulated mocap's clock runs this far ahead of the cameras' (seconds), as the paper's OptiTrack did
MOCAP_CLOCK_OFFSET = 0.007


def _world_pose_of_marker_plate(scenario: Scenario, body: str, t: float) -> np.ndarray:
    """Where the mocap sees a body's plate: its pose in the world times the plate's offset."""
    return scenario.world_pose(body, t) @ T_B_P


def mocap_stream(scenario: Scenario, seed: int = 0, clock_offset: float = MOCAP_CLOCK_OFFSET,
                 position_noise: float = 0.0002,
                 rotation_noise: float = np.deg2rad(0.05),
                 frames: int | None = None) -> tuple[np.ndarray, MocapStreams]:
    """The 120 Hz mocap view of the trial, in the mocap's world frame and clock.

    Rigid bodies: ``assembly`` (frame M on the camera assembly) and one per
    tracked body (its mocap frame P). ``mocap time = camera time + clock_offset``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 120]))
    duration = (scenario.frames if frames is None else min(frames, scenario.frames)) / scenario.fps
    mocap_t = np.arange(0.0, duration + clock_offset, 1.0 / MOCAP_RATE)
    camera_t = mocap_t - clock_offset
    streams: MocapStreams = {}
    pose_functions = {"assembly": lambda t: scenario.assembly_at(t) @ T_A_M}
    for body in scenario.bodies:
        pose_functions[body.name] = partial(_world_pose_of_marker_plate, scenario, body.name)
    for name, pose_at in pose_functions.items():
        positions, quaternions = [], []
        for t in camera_t:
            T = pose_at(float(t))
            noise = Rotation.from_rotvec(rng.normal(0.0, rotation_noise, 3))
            positions.append(T[:3, 3] + rng.normal(0.0, position_noise, 3))
            quaternions.append((noise * Rotation.from_matrix(T[:3, :3])).as_quat())
        streams[name] = (np.array(positions), np.array(quaternions))
    return mocap_t, streams


def _as_list(T: np.ndarray) -> list:
    return [[float(v) for v in row] for row in T]


def write_recording(scenario: Scenario, out: str | Path, seed: int = 0, frames: int | None = None,
                    rgb: bool = True, clock_offset: float = MOCAP_CLOCK_OFFSET,
                    progress: Callable[[int], None] | None = None) -> Path:
    """Write the scenario as a recording folder; returns the folder. ``progress`` gets the frames written."""
    out = Path(out)
    count = _write_frames(scenario, out, seed, frames, rgb, 0.0, progress)
    mocap_t, streams = mocap_stream(scenario, seed=seed, clock_offset=clock_offset, frames=frames)
    write_motive_csv(out / "mocap.csv", mocap_t, streams, MOCAP_RATE, take_name=scenario.name)
    camera, T_L_rgb = rgb_camera()
    meta = {
        "scenario": scenario.name,
        "description": scenario.description,
        "seed": int(seed),
        "frames": count,
        "fps": float(scenario.fps),
        "parameters": {k: float(v) for k, v in scenario.parameters.items()},
        "mocap": {
            "file": "mocap.csv",
            "rate": MOCAP_RATE,
            "clock_offset": float(clock_offset),
            "note": "mocap time = camera time + clock_offset; rigid body 'assembly' is frame M on the camera "
                    "assembly, each other rigid body is its body's mocap frame P",
            "T_M_left": _as_list(se3_inverse(T_A_M) @ T_A_L),
            "T_body_P": _as_list(T_B_P),
        },
        "rgb_camera": {"K": _as_list(camera.K), "D": [float(v) for v in camera.D], "T_left_rgb": _as_list(T_L_rgb),
                       "tag_family": "tag36h11", "tag_size": scenario.tag_plate().tag_size},
    }
    (out / "scenario.yaml").write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
    return out
