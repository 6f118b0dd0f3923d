"""The sliding-window smoother against the simulator's truth."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from mmtrack.config import SmootherConfig, TrackerConfig, load_config
from mmtrack.detect import Blobs
from mmtrack.eval.harness import track_frames
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import Motion, Scenario, get_scenario, paper_rig, plate_body, wander_scenario
from mmtrack.smoother import contract_to_gtsam, gtsam_to_contract
from mmtrack.tracker import Tracker
from tests.helpers import rotation_error

RIG = paper_rig()
PER_FRAME = TrackerConfig(smoother=SmootherConfig(enabled=False))
#: the rail and servo move at constant speeds: the testbed's motion model (hardware/testbed/)
TESTBED = load_config(Path(__file__).resolve().parents[1] / "hardware" / "testbed" / "tracker-testbed.yaml")


def run(scenario: Scenario, frames, config: TrackerConfig, corrupt=None):
    """Track ``frames``; returns (filtered, smoothed) estimates of the first body by frame time."""
    tracker = Tracker(RIG, scenario.bodies, config)
    tracker.keep_smoothed()
    if corrupt is not None:
        detect = tracker.pipeline.detect
        tracker.pipeline.detect = lambda left, right: corrupt(*detect(left, right))
    name = scenario.bodies[0].name
    tracked = track_frames(tracker, frames)
    at_time = {frame.index: round(frame.t, 9) for frame in frames}
    return ({at_time[k]: e for (body, k), e in tracked.filtered.items() if body == name},
            {at_time[k]: e for (body, k), e in tracked.smoothed.items() if body == name})


def errors(frames, estimates, name: str) -> np.ndarray:
    """(N, 6) [position, rotation] errors of the valid estimates."""
    out = []
    for frame in frames:
        e = estimates.get(round(frame.t, 9))
        if e is not None and e.valid:
            T = frame.truth[name]
            out.append(np.concatenate([e.position - T[:3, 3], rotation_error(e.rotation, T[:3, :3])]))
    return np.array(out)


def rmse(err: np.ndarray) -> tuple[float, float]:
    return float(np.sqrt(np.mean(np.sum(err[:, :3] ** 2, axis=1)))), float(np.sqrt(np.mean(np.sum(err[:, 3:] ** 2,
                                                                                                     axis=1))))


@pytest.fixture(scope="module")
def linear_trial():
    scenario = get_scenario("linear-v30")
    return scenario, list(render_frames(scenario, RIG, seed=21))


@pytest.mark.parametrize("name, count", [("angular-w0.20", 120), ("linear-v30", 261)])
def test_smoother_beats_per_frame_poses_on_dynamic_trials(name: str, count: int, linear_trial) -> None:
    scenario = get_scenario(name)
    frames = linear_trial[1] if name == "linear-v30" else list(render_frames(scenario, RIG, seed=21, frames=count))
    body = scenario.bodies[0].name
    per_frame, _ = run(scenario, frames, PER_FRAME)
    _, smoothed = run(scenario, frames, TESTBED)
    p_frame, r_frame = rmse(errors(frames, per_frame, body))
    p_smooth, r_smooth = rmse(errors(frames, smoothed, body))
    print(f"{name}: per-frame {p_frame * 1e3:.3f} mm {np.rad2deg(r_frame):.3f} deg; "
          f"smoothed {p_smooth * 1e3:.3f} mm {np.rad2deg(r_smooth):.3f} deg")
    assert len(smoothed) == len(frames)
    assert p_smooth < p_frame
    assert r_smooth <= 0.7 * r_frame


@pytest.mark.parametrize("markers", ["fixed", "estimated"])
def test_covariance_is_honest(markers: str) -> None:
    """Mean NEES of the 6-D error, filtered and smoothed: 6 for honest covariances.

    On a body that moves as the motion model says (white noise on acceleration, the
    smoother configured with the same spectral densities), five 3 s runs, and a body
    file whose markers are off by the sigma it declares (``landmark_sigma``), as a real
    file's are: held fixed, that error is the consider covariance's; estimated, the
    markers' prior's.
    """
    sigma = SmootherConfig().landmark_sigma
    config = TrackerConfig(smoother=SmootherConfig(acceleration_noise=0.05, angular_acceleration_noise=0.1,
                                                   markers=markers))
    nees = {"filtered": [], "smoothed": []}
    for seed in range(5):
        scenario = wander_scenario(seed, acceleration_noise=0.05, angular_acceleration_noise=0.1)
        frames = list(render_frames(scenario, RIG, seed=seed))
        true_body = scenario.bodies[0]
        rng = np.random.default_rng(100 + seed)
        measured = replace(true_body, markers=true_body.markers + rng.normal(0, sigma, true_body.markers.shape))
        filtered, smoothed = run(replace(scenario, bodies=[measured]), frames, config)
        for label, estimates in (("filtered", filtered), ("smoothed", smoothed)):
            for frame in frames:
                e = estimates[round(frame.t, 9)]
                T = frame.truth[true_body.name]
                err = np.concatenate([e.position - T[:3, 3], rotation_error(e.rotation, T[:3, :3])])
                nees[label].append(err @ np.linalg.solve(e.covariance, err))
    for label, values in nees.items():
        print(f"{markers} markers, {label}: mean NEES {np.mean(values):.2f} over {len(values)} frames")
        assert 3.0 <= np.mean(values) <= 12.0


def epipolar_outliers(rate: float, seed: int):
    """Shift a fraction of right detections along the epipolar line by 5-10 of their sigmas.

    Such a pair still passes every row check, and triangulates a few millimetres off: close
    enough to pass body identification, far enough to bias an unguarded least-squares fit.
    """
    rng = np.random.default_rng(seed)

    def corrupt(left: Blobs, right: Blobs) -> tuple[Blobs, Blobs]:
        uv = right.uv.copy()
        hit = rng.random(len(uv)) < rate
        uv[hit, 0] += rng.choice([-1.0, 1.0], hit.sum()) * rng.uniform(5, 10, hit.sum()) * right.sigma[hit]
        return left, Blobs(uv, right.radius, right.area, right.peak, right.score, right.sigma, right.background,
                           right.noise)

    return corrupt


def test_robust_kernel_bounds_the_damage_of_epipolar_outliers() -> None:
    scenario = get_scenario("occlusion")  # four markers, moving, with occlusions of its own
    frames = list(render_frames(scenario, RIG, seed=3))
    body = scenario.bodies[0].name
    results = {}
    for kernel in ("cauchy", "huber", "none"):
        config = TrackerConfig(smoother=SmootherConfig(robust_kernel=kernel))
        clean = rmse(errors(frames, run(scenario, frames, config)[1], body))
        dirty = rmse(errors(frames, run(scenario, frames, config, epipolar_outliers(0.05, 1))[1], body))
        results[kernel] = (dirty[0] / clean[0], dirty[1] / clean[1])
        print(f"{kernel}: RMSE rises x{results[kernel][0]:.2f} (position), x{results[kernel][1]:.2f} (rotation)")
    assert max(results["cauchy"]) <= 1.25  # the default
    assert max(results["none"]) > 1.25


def test_hidden_marker_coasting_and_reacquisition() -> None:
    scenario = get_scenario("occlusion")
    frames = list(render_frames(scenario, RIG, seed=8, frames=110))
    filtered, _ = run(scenario, frames, TrackerConfig())
    valid = {k: filtered[round(frames[k].t, 9)].valid for k in range(110)}
    assert all(valid[k] for k in range(30, 60))  # one of four markers hidden for 1 s
    assert not any(valid[k] for k in range(90, 100))  # the whole body hidden: coasting
    assert all(k in valid for k in range(90, 100))  # ...but still reported
    assert valid[100]  # re-acquired on the first frame it is back
    err = errors(frames[100:], filtered, "plate4")
    assert np.abs(err[:, :3]).max() < 0.002


def test_jump_is_reacquired_at_once_and_never_smoothed_across() -> None:
    """The plate moves 0.45 m between two frames (a static trial moving to its next pose)."""
    jump = 0.985  # between frames 29 and 30, outside either exposure

    def distance(t: float) -> float:
        return 0.9 if t < jump else 1.35

    scenario = Scenario("jump", "static then moved", Motion(distance, lambda t: 0.1 if t < jump else -0.2), 60,
                        [plate_body()])
    frames = list(render_frames(scenario, RIG, seed=9))
    filtered, smoothed = run(scenario, frames, TrackerConfig())
    first_after = next(k for k, f in enumerate(frames) if f.t >= jump)
    assert filtered[round(frames[first_after].t, 9)].valid
    for estimates in (filtered, smoothed):
        err = errors(frames, estimates, "plate")
        assert len(err) == len(frames)
        assert np.abs(err[:, :3]).max() < 0.005  # no frame of the output lies between the two poses


def test_irregular_and_dropped_frames() -> None:
    scenario = get_scenario("angular-w0.40")
    frames = list(render_frames(scenario, RIG, seed=10))
    rng = np.random.default_rng(2)
    kept = [f for f in frames if rng.random() > 0.3]  # 30 % of frames lost
    filtered, smoothed = run(scenario, kept, TrackerConfig())
    for estimates in (filtered, smoothed):
        err = errors(kept, estimates, "plate")
        assert len(err) == len(kept)
        assert rmse(err)[0] < 0.002


def test_covariance_conversion_round_trip() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    covariance = A @ A.T
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, :3] *= np.linalg.det(T[:3, :3])
    T[:3, 3] = [0.2, -0.1, 1.5]
    pose, gtsam_cov = contract_to_gtsam(T, covariance)
    R, t, back = gtsam_to_contract(pose, gtsam_cov)
    np.testing.assert_allclose(back, covariance, atol=1e-10)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-12)


def test_covariance_conversion_matches_sampled_perturbations() -> None:
    """Perturb X = T^-1 on the right in GTSAM's tangent; the contract's error of T has the converted covariance."""
    import gtsam

    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, :3] = gtsam.Rot3.RzRyRx(0.3, -0.2, 0.5).matrix()
    T[:3, 3] = [0.1, 0.3, 1.2]
    X = gtsam.Pose3(T).inverse()
    sigma = np.diag([0.01, 0.02, 0.015, 0.002, 0.001, 0.003]) ** 2
    samples = []
    for xi in rng.multivariate_normal(np.zeros(6), sigma, 20000):
        T_perturbed = X.compose(gtsam.Pose3.Expmap(xi)).inverse().matrix()
        samples.append(np.concatenate([T_perturbed[:3, 3] - T[:3, 3], rotation_error(T_perturbed[:3, :3], T[:3, :3])]))
    _, _, predicted = gtsam_to_contract(X, sigma)
    sampled = np.cov(np.array(samples).T)
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    # a sample covariance entry scatters by about scale * sqrt(2 / N): allow five of those
    assert np.all(np.abs(sampled - predicted) / scale < 5 * np.sqrt(2 / len(samples)))


def test_pipelined_tracking_gives_the_same_estimates_bit_for_bit() -> None:
    """Detection run ahead in a second thread keeps no tracking state: outputs and their order are unchanged."""
    from mmtrack.io.sources import StereoFrame

    scenario = get_scenario("two-bodies")
    frames = [StereoFrame(f.index, f.t, f.left, f.right) for f in render_frames(scenario, RIG, seed=2, frames=40)]

    def outputs(pipelined: bool, warmed: bool = False) -> list:
        config = TrackerConfig()
        config = replace(config, tracking=replace(config.tracking, pipelined=pipelined))
        tracker = Tracker(RIG, scenario.bodies, config)
        if warmed:  # as a live run is: the worker launched and warmed up before the first frame
            tracker.warm_up()
            assert tracker._launched is not None
        return [(index, [(e.body, e.t, e.valid, e.position.tobytes(), e.quaternion.tobytes(), e.covariance.tobytes())
                         for e in estimates]) for index, estimates in tracker.track(frames)]

    serial = outputs(False)
    assert sum(len(estimates) for _, estimates in serial) >= 70  # both bodies tracked through most frames
    assert outputs(True) == serial
    assert outputs(True, warmed=True) == serial


def _pipelined_events(read_frame, after_each=lambda: None) -> list[tuple[str, int]]:
    """Track six frames pipelined, warmed up first, from a source that calls ``read_frame()`` before handing on
    each frame and a caller that calls ``after_each()`` after each result: the order of the reads and results."""
    from mmtrack.io.sources import StereoFrame

    scenario = get_scenario("occlusion")
    frames = [StereoFrame(f.index, f.t, f.left, f.right) for f in render_frames(scenario, RIG, seed=4, frames=6)]
    config = TrackerConfig()
    tracker = Tracker(RIG, scenario.bodies, replace(config, tracking=replace(config.tracking, pipelined=True)))
    tracker.warm_up()
    events = []

    def source():
        for frame in frames:
            read_frame()
            events.append(("read", frame.index))
            yield frame

    for index, _ in tracker.track(source()):
        events.append(("out", index))
        after_each()
    return events


def test_pipelined_tracking_of_a_slow_source_hands_each_frame_on_before_the_next_is_read() -> None:
    """Looking ahead only pays while the source keeps up: frames that arrive slower than they are tracked (a
    camera at its frame rate) are yielded as soon as they are detected, not two frame periods later."""
    import time

    events = _pipelined_events(lambda: time.sleep(0.5))  # ~100x what tracking a frame takes once warmed up
    assert events == [(kind, i) for i in range(6) for kind in ("read", "out")], events


def test_pipelined_tracking_looks_ahead_while_reading_the_source_is_work() -> None:
    """A recording decoded in the caller's thread is work, not a camera's idle wait: detection keeps running
    ahead of it (the look-ahead that overlaps decoding with detection)."""
    import time

    def decode() -> None:
        busy = time.thread_time() + 0.3  # 0.3 s of this thread's CPU, as decoding is: longer than the caller
        while time.thread_time() < busy:
            pass

    # the caller's work (0.1 s) is far longer than the idle share of a busy read (preemption)
    events = _pipelined_events(decode, lambda: time.sleep(0.1))
    assert [i for kind, i in events if kind == "out"] == list(range(6))
    assert events.index(("read", 3)) < events.index(("out", 1)), events  # looked two frames ahead


def test_blobs_cross_the_process_boundary_unchanged() -> None:
    """The worker's wire format gives back the same numbers, types and memory layout (each column its own
    contiguous, writable float64 array), for empty frames too."""
    import dataclasses
    import pickle

    from mmtrack.detection_process import packed, unpacked

    rng = np.random.default_rng(5)
    for count in (0, 1, 7):
        blobs = Blobs(rng.uniform(0, 640, (count, 2)), *rng.uniform(0, 9, (5, count)), np.float64(rng.uniform(0, 40)),
                      rng.uniform(0, 3), count % 2)
        back = unpacked(pickle.loads(pickle.dumps(packed(blobs))))
        for field in dataclasses.fields(Blobs):
            sent, got = getattr(blobs, field.name), getattr(back, field.name)
            assert type(got) is type(sent), field.name
            if isinstance(sent, np.ndarray):
                assert got.shape == sent.shape and got.dtype == np.float64, field.name
                assert got.flags.c_contiguous and got.flags.writeable, field.name
                assert got.tobytes() == sent.tobytes(), field.name
            else:
                assert got == sent, field.name


def test_messages_of_any_size_cross_a_pipe_whole() -> None:
    """Framed messages larger than the pipe's buffer (an inline frame) arrive whole, in order; a closed pipe
    reads as the end."""
    import os
    import threading

    from mmtrack.detection_process import read_message, write_message

    read_end, write_end = os.pipe()
    big = np.arange(400_000, dtype=np.float64)  # 3.2 MB, fifty times a pipe's buffer
    messages = [("small", 1), big, None, ("after", big[:3])]

    def writer() -> None:
        for message in messages:
            write_message(write_end, message)
        os.close(write_end)

    thread = threading.Thread(target=writer)
    thread.start()
    got = [read_message(read_end) for _ in messages]
    thread.join()
    assert got[0] == ("small", 1) and got[2] is None
    assert np.array_equal(got[1], big) and got[3][0] == "after" and np.array_equal(got[3][1], big[:3])
    with pytest.raises(EOFError):
        read_message(read_end)
    os.close(read_end)


@pytest.mark.parametrize("pull", [True, False])
def test_the_detection_worker_takes_frames_of_another_size_and_layout(pull: bool) -> None:
    """Slots are sized by the first frame; a frame of another size goes inline (or is pulled, as any
    contiguous frame is), a strided view of the slots' size goes through a slot, and each is detected the same."""
    from mmtrack.detect import BlobDetector
    from mmtrack.detection_process import DetectionProcess
    from mmtrack.io.sources import StereoFrame

    frames = list(render_frames(get_scenario("demo"), RIG, seed=4, frames=5))
    half = [StereoFrame(f.index, f.t, np.ascontiguousarray(f.left[::2, ::2]), np.ascontiguousarray(f.right[::2, ::2]))
            for f in frames[2:4]]
    strided = [StereoFrame(f.index, f.t, f.left[:, ::-1], f.right[:, ::-1]) for f in frames[4:]]
    stream = frames[:2] + half + strided
    config = TrackerConfig().detection
    left, right = BlobDetector(config), BlobDetector(config)
    with DetectionProcess(config, pull=pull) as worker:
        for frame, (blobs_left, blobs_right) in worker.detected(stream):
            for blobs, detector, image in ((blobs_left, left, frame.left), (blobs_right, right, frame.right)):
                expected = detector.detect(image)
                assert len(expected) > 0
                assert blobs.uv.tobytes() == expected.uv.tobytes() and blobs.sigma.tobytes() == expected.sigma.tobytes()


def _child_can_read_this_process() -> bool:
    """Whether a child process may read this one's memory here (the kernel's say, asked independently of the
    worker: a script that reads a known buffer of ours with process_vm_readv)."""
    import os
    import subprocess
    import sys

    from mmtrack.detection_process import _grant_reads, _reads_granted_to

    probe = np.frombuffer(os.urandom(32), dtype=np.uint8).copy()
    # the child reads once its stdin closes: after this process has granted it the reads, where that is needed
    script = ("import sys; from mmtrack.detection_process import CrossMemoryReader; sys.stdin.read(); "
              f"print(CrossMemoryReader({os.getpid()}).can_read({probe.ctypes.data}, "
              f"bytes.fromhex('{probe.tobytes().hex()}')))")
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
    held = _reads_granted_to
    granted = _grant_reads(child.pid) if held is None else False
    child.stdin.close()
    answer = child.stdout.read().strip()
    child.wait(timeout=60)
    if held is None and granted:
        from mmtrack.detection_process import _revoke_reads

        _revoke_reads(child.pid)
    return granted and answer == "True"


def test_a_pulling_worker_is_safe_with_a_source_that_reuses_its_buffers() -> None:
    """Where the kernel lets the worker read this process's memory it pulls each frame itself; a source that
    writes every frame into the same two arrays (as a camera driver may) still gets each frame's own blobs,
    because it is not asked for the next frame before the worker has read the last. Without that wait, the
    source's next write races the worker's read of the frame before it."""
    from mmtrack.detect import BlobDetector
    from mmtrack.detection_process import DetectionProcess
    from mmtrack.io.sources import StereoFrame

    frames = list(render_frames(get_scenario("two-bodies"), RIG, seed=6, frames=24))
    config = TrackerConfig().detection
    left_detector, right_detector = BlobDetector(config), BlobDetector(config)
    expected = [(left_detector.detect(f.left).uv.tobytes(), right_detector.detect(f.right).uv.tobytes())
                for f in frames]
    assert len({uv for uv, _ in expected}) == len(frames)  # every frame's blobs differ: a stale read would show
    left, right = np.empty_like(frames[0].left), np.empty_like(frames[0].right)

    def reusing():
        for f in frames:
            np.copyto(left, f.left)
            np.copyto(right, f.right)
            yield StereoFrame(f.index, f.t, left, right)

    with DetectionProcess(config) as worker:
        got = [(blobs_left.uv.tobytes(), blobs_right.uv.tobytes()) for _, (blobs_left, blobs_right)
               in worker.detected(reusing())]
        pulling = worker.pulling
    assert got == expected
    assert pulling == _child_can_read_this_process()


def test_a_worker_pulls_the_frames_of_a_busy_caller_and_is_handed_those_of_an_idle_one() -> None:
    """A caller with work in hand between frames (a recording) leaves the copy to the worker; one that waits on
    its source longer than it works (a camera at its frame rate) waits for each frame's blobs at once, and
    copies the frame into a slot itself. Both get each frame's own blobs."""
    import time

    from mmtrack.detect import BlobDetector
    from mmtrack.detection_process import DetectionProcess

    frames = list(render_frames(get_scenario("demo"), RIG, seed=8, frames=8))
    config = TrackerConfig().detection
    detector = BlobDetector(config)
    expected = [detector.detect(f.left).uv.tobytes() for f in frames]

    def slow():
        for frame in frames:
            time.sleep(0.05)
            yield frame

    for source, busy in ((frames, True), (slow(), False)):
        with DetectionProcess(config) as worker:
            got = []
            for _, (blobs_left, _) in worker.detected(source):
                got.append(blobs_left.uv.tobytes())
                if busy:  # the caller's work on each frame
                    end = time.thread_time() + 0.01
                    while time.thread_time() < end:
                        pass
            pulled = worker.frames_pulled
            pulling = worker.pulling
        assert got == expected
        if pulling:
            assert (pulled >= len(frames) - 2) if busy else pulled == 0, (busy, pulled)


def test_the_worker_attaches_to_the_callers_segment_without_a_resource_tracker_of_its_own() -> None:
    """An attachment must neither start a tracker in the attaching process (a third interpreter in the first
    frames' time) nor leave the segment to be unlinked when it ends: the caller owns it."""
    import subprocess
    import sys
    from multiprocessing import shared_memory

    segment = shared_memory.SharedMemory(create=True, size=64)
    try:
        segment.buf[:5] = b"hello"
        script = ("from multiprocessing import resource_tracker; from mmtrack.detection_process import _attach; "
                  f"m = _attach({segment.name!r}); print(bytes(m.buf[:5]).decode(), "
                  "resource_tracker._resource_tracker._pid is None); m.close()")
        answer = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
        assert answer.stdout.split() == ["hello", "True"], answer.stderr
        assert "leaked" not in answer.stderr
        again = shared_memory.SharedMemory(name=segment.name)  # still there once the child has ended
        assert bytes(again.buf[:5]) == b"hello"
        again.close()
    finally:
        segment.close()
        segment.unlink()


def test_reads_of_the_callers_memory_are_granted_as_yama_allows(monkeypatch: pytest.MonkeyPatch) -> None:
    """Scope 0 needs no grant; scope 1 names one worker at a time (a second would revoke the first's reads, so it
    is refused and uses the slots), and the grant is free again once that worker is closed; scopes 2-3 never."""
    from mmtrack import detection_process

    named: list[int] = []
    monkeypatch.setattr(detection_process, "_set_ptracer", lambda pid: named.append(pid) or True)
    monkeypatch.setattr(detection_process, "_reads_granted_to", None)
    monkeypatch.setattr(detection_process, "_yama_scope", lambda: 0)
    assert detection_process._grant_reads(101) and named == []
    monkeypatch.setattr(detection_process, "_yama_scope", lambda: 1)
    assert detection_process._grant_reads(101) and named == [101]
    assert not detection_process._grant_reads(102) and named == [101]
    detection_process._revoke_reads(102)  # not the holder: nothing changes
    assert named == [101]
    detection_process._revoke_reads(101)
    assert named == [101, 0]
    assert detection_process._grant_reads(102) and named == [101, 0, 102]
    detection_process._revoke_reads(102)
    monkeypatch.setattr(detection_process, "_yama_scope", lambda: 2)
    assert not detection_process._grant_reads(103) and named == [101, 0, 102, 0]


def test_a_refused_cross_memory_read_is_an_error_not_a_frame() -> None:
    """A span the kernel will not read (here: an address no process maps) raises OSError, and the probe says no."""
    import os

    from mmtrack.detection_process import CrossMemoryReader

    reader = CrossMemoryReader(os.getpid())
    with pytest.raises(OSError, match="process_vm_readv"):
        reader.read([np.empty(16, np.uint8)], [8])
    assert not reader.can_read(8, bytes(16))


def test_a_launched_detection_worker_ends_however_it_is_left() -> None:
    """A worker launched ahead of frames that never came: closed, or dropped without a close (a tracker warmed
    up for a live run whose cameras failed to open), its process exits rather than lingering."""
    import gc

    from mmtrack.detection_process import DetectionProcess

    closed = DetectionProcess(TrackerConfig().detection)
    closed.launch()
    process = closed._process
    assert closed.wait_ready() == 2  # its warm-up frame's blobs, found in the worker
    closed.close()
    assert process.wait(timeout=60) == 0
    dropped = DetectionProcess(TrackerConfig().detection)
    dropped.launch()
    process = dropped._process
    del dropped
    gc.collect()
    assert process.wait(timeout=60) == 0


def test_smoothed_estimates_only_when_asked_for() -> None:
    scenario = get_scenario("demo")
    frames = list(render_frames(scenario, RIG, seed=3, frames=20))
    plain = Tracker(RIG, scenario.bodies, TrackerConfig())
    for frame in frames:
        plain.process(frame.left, frame.right, frame.t)
        assert plain.smoothed == []
    assert plain.finish() == []
    _, smoothed = run(scenario, frames, TrackerConfig())  # run() asks for them
    assert len(smoothed) == len(frames)
    assert all(e.kind == "smoothed" and np.all(np.isfinite(e.covariance)) for e in smoothed.values())


def _demo_observations(seed: int, distance: float = 1.3, noise_px: float = 0.02):
    """The demo body swaying ``distance`` ahead, observed directly (detections ``noise_px`` off):
    ``observation(k)``."""
    from mmtrack.observation import MarkerCorrections, observe
    from mmtrack.pose import PoseFit

    body, settings = get_scenario("demo").bodies[0], TrackerConfig().smoother
    markers = len(body.markers)
    rng = np.random.default_rng(seed)

    def observation(k: int):
        R, t = np.eye(3), np.array([0.02 * np.sin(k / 50), 0.0, distance])
        uv_left, uv_right = RIG.project(body.markers @ R.T + t)
        blobs = [Blobs(uv + rng.normal(0, noise_px, uv.shape),
                       *(np.full(markers, v) for v in (3.0, 20.0, 100.0, 1.0, noise_px)), 10.0, 2.0)
                 for uv in (uv_left, uv_right)]
        zero = np.zeros((markers, 2))
        index = np.arange(markers)
        return observe(RIG, body, index, *blobs, index, index, MarkerCorrections(zero, zero, np.zeros(markers)),
                       settings.pixel_sigma, "predicted", PoseFit(R, t, 1e-6 * np.eye(6), 0.0, 2 * markers - 6, 0.02))

    return body, settings, observation


def test_the_window_holds_a_bounded_graph_over_a_long_stream() -> None:
    """iSAM2 reuses the slots of marginalised factors: the graph, and so the cost a frame, stays flat.

    Without slot reuse iSAM2 keeps every factor slot it ever filled, and an
    update grew from 1.5 to 6.5 ms over 40k frames.
    """
    from mmtrack.factors import MeasurementFactors
    from mmtrack.smoother import BodyWindow

    body, settings, observation = _demo_observations(1)
    fps = 60.0
    window = BodyWindow(body, MeasurementFactors(RIG, settings), settings, observation(0), 0.0)
    sizes, variables = [], []
    for k in range(1, 1500):
        window.add(observation(k), k / fps)
        if k % 250 == 0:
            sizes.append(window.smoother.getFactorsUnsafe().size())
            variables.append(window.smoother.getLinearizationPoint().size())
    assert max(sizes) == min(sizes), sizes
    # the lag (0.3 s: 18 frames) plus up to the frames between marginalisations, two variables each
    assert max(variables) <= 2 * (int(settings.lag * fps) + 1 + window._marginalize_every), variables


def _held_stream(fps: float, frames: int, distance: float, noise_px: float):
    """A window fed the demo's observations; after each frame: (window, frame index, the graph's poses)."""
    from mmtrack.factors import MeasurementFactors
    from mmtrack.smoother import BodyWindow

    body, settings, observation = _demo_observations(3, distance, noise_px)
    window = BodyWindow(body, MeasurementFactors(RIG, settings), settings, observation(0), 0.0)
    for k in range(1, frames):
        window.add(observation(k), k / fps)
        theta = window.smoother.getLinearizationPoint()
        symbols = [gtsam.Symbol(key) for key in theta.keys()]
        yield window, k, {s.index(): theta.atPose3(s.key()) for s in symbols if s.chr() == ord("x")}


@pytest.mark.parametrize("fps, distance, noise_px, held", [(240.0, 1.3, 0.02, True), (60.0, 0.8, 0.01, True),
                                                            (4.0, 0.8, 0.01, True), (2.0, 0.8, 0.01, True),
                                                            (60.0, 4.0, 0.05, False)])
def test_old_poses_keep_their_linearisation_point_where_the_factors_stay_linear(fps: float, distance: float,
                                                                                   noise_px: float, held: bool) -> None:
    """A pose two frames old is held where it was last linearised (iSAM2's ``noRelinKeys``) when
    :func:`mmtrack.smoother.holdable`: its point no longer moves, and the window's held keys are exactly such
    poses still in the graph (none left behind at 4 or 2 fps, where the lag holds fewer frames than that, and
    at 2 fps a frame leaves it before it is old enough to be held). A far
    body's rotation is too uncertain for that (4 m, 0.05 px: the term is ~4 sigmas): none of its poses is held,
    and they are relinearised as they move.
    """
    from mmtrack.smoother import _HELD_AFTER

    points: dict[int, gtsam.Pose3] = {}
    old = kept = moved = 0
    for window, k, poses in _held_stream(fps, 200, distance, noise_px):
        held_now = [gtsam.Symbol(key).index() for key in window._held]
        assert held_now == sorted(held_now) and set(held_now) <= set(poses)
        assert all(j <= k - _HELD_AFTER for j in held_now)
        for j, pose in poses.items():
            if j > k - _HELD_AFTER:
                points[j] = pose  # its point at the last update before it is that old
            elif j in points:
                old += 1
                kept += j in held_now
                if j in held_now:
                    assert pose.equals(points[j], 0.0), (k, j)
                else:
                    moved += not pose.equals(points[j], 0.0)
    if held:
        assert kept >= 0.9 * old > 0
    else:
        assert kept == 0 and moved > 0.5 * old


def test_holdable_bounds_the_second_order_image_motion_of_a_rotation() -> None:
    """:func:`mmtrack.smoother.holdable`'s term. A held pose's factors are linear in ``p = X^-1 m`` (the pinhole
    is linearised at their anchor) and ``p`` is nonlinear in X only through its rotation: ``X exp(omega)`` moves
    p to ``exp(-omega) p``, whose part beyond ``p - omega x p``, seen through the pinhole's Jacobian, is at most
    ``f |omega|^2 / 2`` pixels times ``|p| (1 + |p_xy| / z) / z`` (1 on the axis). Checked by sampling omega of
    random covariances at random points, with ``|omega|^2`` bounded by ``tr(C)`` times omega's own chi-square.
    """
    from mmtrack.geometry import so3_exp
    from mmtrack.smoother import _HELD_NONLINEARITY, holdable

    rng = np.random.default_rng(4)
    f = 286.0
    largest = 0.0
    for _ in range(200):
        A = rng.normal(size=(3, 3)) * 10 ** rng.uniform(-3.5, -1.5)
        C = A @ A.T
        z = rng.uniform(0.5, 5.0)
        p = np.array([*rng.uniform(-0.8, 0.8, 2) * z, z])
        J = (f / z) * np.array([[1.0, 0.0, -p[0] / z], [0.0, 1.0, -p[1] / z]])
        field = np.linalg.norm(p) * (1 + np.linalg.norm(p[:2]) / z) / z
        for omega in rng.multivariate_normal(np.zeros(3), C, 20):
            beyond = so3_exp(-omega) @ p - (p - np.cross(omega, p))
            chi2 = omega @ np.linalg.solve(C, omega)
            share = np.linalg.norm(J @ beyond) / (0.5 * f * np.trace(C) * chi2 * field)
            largest = max(largest, share)
    assert 0.05 < largest <= 1.0 + 1e-6, largest
    assert holdable(2e-6, f, 0.01) and not holdable(2e-6, f, 0.5 * f * 2e-6 / _HELD_NONLINEARITY * 0.99)


def test_leaves_of_reads_the_bayes_tree() -> None:
    """A chain with the oldest frame at the bottom has it as a leaf; a frame with a newer one below it is not."""
    from mmtrack.smoother import leaves_of

    chain = ('digraph G{\n1[label="x2, v2, x3, v3"];\n1->2\n2[label="x1, v1 : v2, x2"];\n2->3\n'
             '3[label="v0, x0 : v1, x1"];\n}')
    assert leaves_of(chain, {"x0", "v0"}) and leaves_of(chain, {"x0", "v0", "x1", "v1"})
    assert not leaves_of(chain, {"x1", "v1"})  # frame 0 hangs below it
    assert not leaves_of(chain, {"x2"})  # a clique partly leaving with a staying one below
    scrambled = ('digraph G{\n1[label="x2, v2, x3, v3"];\n1->2\n2[label="v0, x0 : v2, x2"];\n2->3\n'
                 '3[label="x1, v1 : v0, x0"];\n}')
    assert not leaves_of(scrambled, {"x0", "v0"})
    merged = 'digraph G{\n1[label="x2, v2, x3, v3"];\n1->2\n2[label="v1, x1, x0, v0 : v2, x2"];\n}'
    assert leaves_of(merged, {"x1", "v1"}) and leaves_of(merged, {"x1", "v1", "x0", "v0"})
    assert not leaves_of(merged, {"x0", "v0"})  # eliminated after a staying frame in their clique


def test_a_window_whose_tree_is_not_in_time_order_is_reordered_before_it_marginalises(monkeypatch) -> None:
    """Marginalisation needs the leaving frames at the leaves of iSAM2's tree. Where an update has put a newer
    frame below them, the window must re-eliminate first (not crash, not corrupt the graph: a release build
    of GTSAM does not check) and give the estimates of a window whose tree stayed in time order."""
    import gtsam

    from mmtrack import smoother
    from mmtrack.factors import MeasurementFactors

    body, settings, observation = _demo_observations(2)
    observations = [observation(k) for k in range(200)]
    reordered = []
    eliminate_first = smoother.BodyWindow._eliminate_first
    monkeypatch.setattr(smoother.BodyWindow, "_eliminate_first",
                        lambda self, *args: (reordered.append(self.k), eliminate_first(self, *args)))

    def track(scatter: bool):
        window = smoother.BodyWindow(body, MeasurementFactors(RIG, settings), settings, observations[0], 0.0)
        out = []
        for k in range(1, len(observations)):
            window.add(observations[k], k / 60.0)
            # Before each marginalisation, the whole window is re-eliminated, with the same relinearisation
            # either way: only the ordering differs. In order, the newest frame goes last; scattered, the oldest
            # frame that will stay goes first, to the bottom of the tree, below a frame about to leave.
            if (k + 1) % window._marginalize_every == 0:
                staying = min(j for j, t, *_ in window.window if t >= (k + 1) / 60.0 - settings.lag)
                first = staying if scatter else k
                everything, groups = gtsam.KeyList(), gtsam.KeyGroupMap()
                for key in window.smoother.getLinearizationPoint().keys():
                    everything.push_back(key)
                    groups.insert2(key, 1 if scatter else 0)
                for key in (gtsam.symbol("x", first), gtsam.symbol("v", first)):
                    groups.erase(key)
                    groups.insert2(key, 0 if scatter else 1)
                window.smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], groups, None, everything)
            window._read_back()
            out.append((window.pose.matrix(), window.covariance, window.smoother.getLinearizationPoint().keys()))
        return out

    in_order = track(False)
    assert reordered == []
    scattered = track(True)
    assert reordered, "the scattering update never left a leaving frame above a staying one"
    # iSAM2 relinearises and back-substitutes only past thresholds, so its estimates depend on the tree's shape,
    # by thousandths of a sigma here; a lost or corrupted frame would move them by sigmas
    for (pose, covariance, keys), (pose_ref, covariance_ref, keys_ref) in zip(scattered, in_order, strict=True):
        assert list(keys) == list(keys_ref)
        sigma = np.sqrt(np.diag(covariance_ref))
        assert np.all(np.abs(gtsam.Pose3.Logmap(gtsam.Pose3(pose_ref).between(gtsam.Pose3(pose)))) < 0.01 * sigma)
        assert np.all(np.abs(covariance - covariance_ref) < 1e-3 * np.outer(sigma, sigma))


def test_auto_refines_the_markers_of_a_file_that_states_their_sigmas() -> None:
    """``smoother.markers: auto``: a measured file (define/refine write sigmas) is refined in the window,
    a file without them is held fixed; ``fixed`` and ``estimated`` hold for every file."""
    from mmtrack.smoother import fixed_markers

    plain = plate_body()
    measured = replace(plain, marker_sigma=np.full(plain.markers.shape, 1e-4))
    assert fixed_markers(plain, SmootherConfig()) and not fixed_markers(measured, SmootherConfig())
    for body in (plain, measured):
        assert fixed_markers(body, SmootherConfig(markers="fixed"))
        assert not fixed_markers(body, SmootherConfig(markers="estimated"))


def test_a_pose_goes_into_the_values_by_keyword_or_else_by_position(monkeypatch) -> None:
    """The smoother's keyword insert, and its fallback for a GTSAM whose wrapper names the arguments otherwise."""
    import gtsam

    from mmtrack import smoother

    pose = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, -2.0, 0.5]))
    values = gtsam.Values()
    smoother._insert_pose(values, 7, pose)
    assert values.atPose3(7).equals(pose, 0.0)

    class PositionalValues(gtsam.Values):
        def insert(self, *args, **kwargs):
            if kwargs:
                raise TypeError("insert(): incompatible function arguments")
            return super().insert(*args)

    monkeypatch.setattr(smoother.gtsam, "Values", PositionalValues)
    fallback = smoother._pose_insertion()
    values = PositionalValues()
    fallback(values, 8, pose)
    assert values.atPose3(8).equals(pose, 0.0)
