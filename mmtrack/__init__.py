"""mmtrack: mobile motion capture with a near-infrared stereo pair.

Frames → detections → stereo matches → 3-D points → body identification →
factor graph → pose estimates with covariances.
"""

from mmtrack.errors import InputFileError, MmtrackError
from mmtrack.rig import Camera, StereoRig, load_rig, save_rig

__all__ = ["Camera", "InputFileError", "MmtrackError", "StereoRig", "load_rig", "save_rig"]
__version__ = "0.1.0"
