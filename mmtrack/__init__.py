"""mmtrack: mobile motion capture with a near-infrared stereo pair.

Frames → detections → stereo matches → 3-D points → body identification →
factor graph → pose estimates with covariances.
"""

TYPE_CHECKING = False  # typing's own flag, without importing typing at start-up
if TYPE_CHECKING:  # what type checkers and editors see; at run time, __getattr__ below
    from mmtrack.bodies import BodyModel, load_bodies
    from mmtrack.config import TrackerConfig, load_config
    from mmtrack.errors import InputFileError, MmtrackError
    from mmtrack.estimate import PoseEstimate
    from mmtrack.io.rig_files import load_rig, save_rig
    from mmtrack.rig import Camera, StereoRig
    from mmtrack.tracker import Tracker

    __version__: str

# The public names are imported when first used (PEP 562), not with the package: ``import mmtrack.cli`` then
# costs milliseconds instead of GTSAM's and OpenCV's second or two, so a Ctrl-C while a command starts up
# reaches the command line's handler (one line, exit 130) instead of a traceback from the import.
_PUBLIC = {
    "BodyModel": "mmtrack.bodies", "load_bodies": "mmtrack.bodies",
    "TrackerConfig": "mmtrack.config", "load_config": "mmtrack.config",
    "InputFileError": "mmtrack.errors", "MmtrackError": "mmtrack.errors",
    "PoseEstimate": "mmtrack.estimate",
    "Camera": "mmtrack.rig", "StereoRig": "mmtrack.rig", "load_rig": "mmtrack.io.rig_files",
    "save_rig": "mmtrack.io.rig_files",
    "Tracker": "mmtrack.tracker",
}


def __getattr__(name: str) -> object:
    if name == "__version__":  # looked up when asked for: importlib.metadata would cost every start-up ~40 ms
        globals()[name] = _version()
        return globals()[name]
    if name not in _PUBLIC:
        raise AttributeError(f"module 'mmtrack' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(_PUBLIC[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])


__all__ = [
    "BodyModel", "Camera", "InputFileError", "MmtrackError", "PoseEstimate", "StereoRig", "Tracker", "TrackerConfig",
    "load_bodies", "load_config", "load_rig", "save_rig",
]


def _version() -> str:
    """The installed distribution's version: pyproject.toml is its one source."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mmtrack")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"
