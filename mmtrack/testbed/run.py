"""``mmtrack testbed run``: a protocol's trials on the rig's devices, or on their doubles (``--dry-run``).

Its own module because the dry run's doubles (:mod:`mmtrack.testbed.simulated_testbed`) are built on the trial
runner's types: the runner (:mod:`mmtrack.testbed.trials`) does not know them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mmtrack.errors import MmtrackError
from mmtrack.testbed.trials import LiveCameras, RenderedCameras, Trial, TrialRunner, live_devices, load_protocol


def run_protocol(path: str | Path, out: str | Path, dry_run: bool = False, seed: int = 0,
                 progress: Callable[[str], None] | None = None, trials: list[Trial] | None = None) -> list[Path]:
    """Every trial of the protocol file (or ``trials`` of it), each into its own folder under ``out``."""
    protocol = load_protocol(path)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise MmtrackError(f"--out {out}: exists and is not an empty folder (trials are recorded once)")
    testbed = None
    bodies_file = None
    cameras: RenderedCameras | LiveCameras
    if dry_run:
        from mmtrack.testbed.simulated_testbed import SimulatedTestbed

        testbed = SimulatedTestbed(protocol, seed=seed)
        devices = testbed.devices()
        cameras = RenderedCameras(testbed, protocol, seed=seed)
    else:
        from mmtrack.bodies import load_bodies
        from mmtrack.config import load_config
        from mmtrack.io.rig_files import load_rig

        settings = protocol.section("cameras")
        base = Path(protocol.source).parent
        rig = load_rig(base / settings["rig"])
        bodies_file = base / settings["bodies"]
        load_bodies(bodies_file)  # refused now, not after an hour of trials
        devices = live_devices(protocol)
        cameras = LiveCameras(protocol, rig, load_config(base / settings["config"] if settings["config"] else None))
    try:
        runner = TrialRunner(protocol, out, devices, cameras, progress=progress)
        folders = runner.run(trials)
        if bodies_file is not None:
            for folder in folders:
                (folder / "bodies.yaml").write_bytes(bodies_file.read_bytes())
        return folders
    finally:
        cameras.close()
        devices.close()
        if testbed is not None:
            testbed.close()
