"""mmtrack: mobile motion capture with a near-infrared stereo pair.

Frames → detections → stereo matches → 3-D points → body identification →
factor graph → pose estimates with covariances.
"""

from mmtrack.bodies import BodyModel, load_bodies
from mmtrack.config import TrackerConfig, load_config
from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.estimate import PoseEstimate
from mmtrack.rig import Camera, StereoRig, load_rig, save_rig
from mmtrack.tracker import Tracker

__all__ = [
    "BodyModel", "Camera", "InputFileError", "MmtrackError", "PoseEstimate", "StereoRig", "Tracker", "TrackerConfig",
    "load_bodies", "load_config", "load_rig", "save_rig",
]
__version__ = "0.1.0"
