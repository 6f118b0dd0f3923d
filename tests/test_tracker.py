"""The public tracker (contracts.md's Python API): from files, frame by frame, or over a whole source."""

from __future__ import annotations

import weakref
from pathlib import Path

import numpy as np
import pytest

from mmtrack import Tracker
from mmtrack.io.sources import StereoSource
from mmtrack.sim.record import write_recording
from mmtrack.sim.testbed import get_scenario


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_recording(get_scenario("demo"), tmp_path_factory.mktemp("tracker") / "rec", seed=6, frames=20,
                           rgb=False)


def _source(recording: Path) -> StereoSource:
    return StereoSource(recording / "left", recording / "right", stamps=recording / "stamps.csv")


def test_from_files_and_process_frame_by_frame(recording: Path) -> None:
    tracker = Tracker.from_files(rig=recording / "rig.yaml", bodies=recording / "bodies.yaml")
    out = [tracker.process(f.left, f.right, f.t) for f in _source(recording)]
    assert all(len(estimates) == 1 for estimates in out)
    e = out[-1][0]
    assert e.body == "plate4" and e.valid and e.position.shape == (3,) and e.quaternion.shape == (4,)
    assert e.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(e.covariance) > 0)


def test_track_yields_every_frame_in_order_filtered_or_smoothed(recording: Path) -> None:
    tracker = Tracker.from_files(rig=recording / "rig.yaml", bodies=recording / "bodies.yaml")
    filtered = list(tracker.track(_source(recording)))
    assert [k for k, _ in filtered] == list(range(20))
    tracker = Tracker.from_files(rig=recording / "rig.yaml", bodies=recording / "bodies.yaml")
    smoothed = [e for _, estimates in tracker.track(_source(recording), estimate="smoothed") for e in estimates]
    # each frame's estimate once, yielded with the frame at which the window had moved past it, then the rest
    assert [e.t for e in smoothed] == [f.t for f in _source(recording)]
    assert all(e.kind == "smoothed" for e in smoothed)


def test_images_that_are_no_frames_are_refused(recording: Path) -> None:
    tracker = Tracker.from_files(rig=recording / "rig.yaml", bodies=recording / "bodies.yaml")
    frame = next(iter(_source(recording)))
    with pytest.raises(ValueError):
        tracker.process(frame.left[:100], frame.right, 0.0)
    with pytest.raises(ValueError):
        tracker.process(frame.left, frame.right, float("nan"))


def test_a_warm_up_freezes_what_exists_out_of_the_garbage_collectors_passes() -> None:
    """A full collection walks every object there is (~90 ms with the libraries loaded): after the warm-up, the
    objects made before it are frozen (not walked by collections), and the collector still works."""
    import gc

    from mmtrack.config import TrackerConfig
    from mmtrack.sim.generalization import random_body, random_rig

    rng = np.random.default_rng(3)
    rig = random_rig(rng)
    made_before = [[k] for k in range(1000)]  # containers: objects the collector tracks
    tracker = Tracker(rig, [random_body(rng, "a", 1)], TrackerConfig())
    tracker.warm_up()
    walked = {id(o) for o in gc.get_objects()}  # every generation but the frozen one
    assert not any(id(o) in walked for o in made_before)
    assert gc.isenabled()
    cycle = _Cycle()
    cycle.me = cycle
    made_after = weakref.ref(cycle)
    del cycle
    gc.collect()
    assert made_after() is None  # garbage made after the warm-up is still collected


class _Cycle:
    me: _Cycle


#: run in a fresh interpreter (this one has loaded every kernel already): per generated scene, a tracker warmed up,
#: then its stream tracked; prints the compiled kernels that stream loaded for the first time
_COLD_KERNELS_SCRIPT = """
import sys, numba
from mmtrack.config import TrackerConfig
from mmtrack.sim.generalization import generate_scenes
from mmtrack.sim.record import render_frames
from mmtrack.tracker import Tracker
from mmtrack.sim.testbed import get_scenario, paper_rig
wanted = sys.argv[1].split(",")
generated = list(generate_scenes(max(int(k) for k in wanted if k.isdigit()) + 1, 30, 0))
def signatures():
    return {(m.__name__, name): set(map(str, obj.signatures)) for m in list(sys.modules.values())
            if getattr(m, "__name__", "").startswith("mmtrack") for name, obj in vars(m).items()
            if isinstance(obj, numba.core.registry.CPUDispatcher)}
for k in wanted:
    scene, rig, seed = (generated[int(k)], generated[int(k)].rig, generated[int(k)].seed) if k.isdigit() else (
        get_scenario(k), paper_rig(), 0)
    tracker = Tracker(rig, scene.bodies, TrackerConfig())
    tracker.warm_up()
    before = signatures()
    for frame in render_frames(scene, rig, seed=seed, frames=120):
        tracker.process(frame.left, frame.right, frame.t)
    print(k, sorted(module + "." + name for (module, name), sigs in signatures().items()
                    if sigs - before.get((module, name), set())))
"""


def test_after_a_warm_up_a_users_stream_loads_no_compiled_kernel() -> None:
    """numba loads a kernel on its first call with each argument layout: 15-20 ms each, ~170 ms a frame where the
    warm-up had not reached the tracking path. Generated scene 7 is a body the warm-up's first placement does not
    find (six disc markers, up close), scene 9 a flat one that comes to need its mirror pose, and the bench's
    occlusion hides every marker (a frame with no stereo pairs): after the warm-up, their streams must load
    nothing. Each is checked after the ones before it in one fresh interpreter (what an earlier one loaded is not
    counted against a later one)."""
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", _COLD_KERNELS_SCRIPT, "occlusion,7,9"], capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split("\n")[:3] == ["occlusion []", "7 []", "9 []"], result.stdout


def test_a_warm_up_tracks_its_own_bodies_and_leaves_the_tracker_as_it_was(recording: Path) -> None:
    """The warm-up (run before live cameras start) must reach the smoother, on rigs and bodies it was not made
    for, and must not touch the tracker it warms: the same frames give the same estimates, bit for bit."""
    from mmtrack.config import TrackerConfig
    from mmtrack.sim.generalization import random_body, random_rig

    rng = np.random.default_rng(12)
    for _ in range(4):
        rig = random_rig(rng)
        bodies = [random_body(rng, "a", 1)]
        bodies.append(random_body(rng, "b", 2, bodies))
        # one body acquired and followed through the frames, at least (one frame may be lost to acquisition)
        assert Tracker(rig, bodies, TrackerConfig()).warm_up() >= Tracker.WARM_UP_FRAMES - 1
    cold = Tracker.from_files(rig=recording / "rig.yaml", bodies=recording / "bodies.yaml")
    warm = Tracker.from_files(rig=recording / "rig.yaml", bodies=recording / "bodies.yaml")
    assert warm.warm_up() >= Tracker.WARM_UP_FRAMES - 1  # the first frame is the acquisition, a per-frame fit at worst
    for frame in _source(recording):
        expected, got = cold.process(frame.left, frame.right, frame.t), warm.process(frame.left, frame.right, frame.t)
        assert [(e.body, e.t, e.position.tobytes(), e.covariance.tobytes()) for e in got] == \
            [(e.body, e.t, e.position.tobytes(), e.covariance.tobytes()) for e in expected]
