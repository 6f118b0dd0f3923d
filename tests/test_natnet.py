"""The NatNet client against a simulated Motive on loopback: NatNet 3.1 and 4.1 layouts, bad packets."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mmtrack.eval.evaluate import load_tracks
from mmtrack.testbed.natnet import NatNetClient, NatNetError, NatNetRecorder
from mmtrack.testbed.simulated_natnet import SimulatedMotive, SimulatedRigidBody

PLATE = np.array([[-0.09, -0.05, 0.0], [0.07, -0.05, 0.0], [0.06, 0.075, 0.0], [-0.075, 0.07, 0.0]])


def _circling(radius: float, height: float, turn_rate: float):
    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        angle = turn_rate * t
        position = np.array([radius * np.cos(angle), height, radius * np.sin(angle)])
        return position, Rotation.from_rotvec([0.0, angle, 0.0]).as_quat()
    return pose


def _bodies() -> list[SimulatedRigidBody]:
    return [SimulatedRigidBody(1, "assembly", _circling(0.0, 0.4, 0.5), PLATE),
            SimulatedRigidBody(2, "plate", _circling(1.2, 0.9, 1.0), PLATE * 1.3,
                               lost=lambda t: 0.30 <= t < 0.40)]


FAULTS = {10: "truncate", 20: "junk", 30: "bad size", 40: "unknown", 50: "drop"}


@pytest.mark.parametrize("version", [(3, 1, 0, 0), (4, 1, 0, 0)])
def test_rigid_bodies_are_recorded_and_bad_packets_dropped_and_counted(tmp_path: Path, version) -> None:
    out = tmp_path / "natnet.csv"
    with SimulatedMotive(_bodies(), version=version, faults=FAULTS, seed=3) as motive:
        client = NatNetClient(server="127.0.0.1", command_port=motive.port, local="127.0.0.1", timeout_s=2.0)
        recorder = NatNetRecorder(out)
        client.on_frame(recorder.write)
        description = client.connect()
        assert description.natnet_version == version and description.clock_frequency == 10_000_000
        assert client.names == {1: "assembly", 2: "plate"}
        client.start()
        motive.stream(0.6)
        for _ in range(50):  # until the 71 frames sent (one dropped) and the two answers are in
            if client.stats.packets >= 71 + 2:
                break
            time.sleep(0.02)
        client.close()
        recorder.close()
    stats = client.stats
    assert stats.frames == 72 - len(FAULTS) == len(motive.sent)
    assert (stats.truncated, stats.malformed, stats.other) == (2, 1, 1), stats  # truncate + bad size; junk; unknown
    tracks = load_tracks(out)  # the recording reads as a truth file
    sent_times = np.array([t for _, t in motive.sent])
    for body in _bodies():
        track = tracks[body.name]
        assert len(track) == len(sent_times)
        lost = np.array([body.lost(t) for t in sent_times])
        np.testing.assert_array_equal(track.valid, ~lost)
        truth = [body.pose(t) for t in sent_times[~lost]]
        np.testing.assert_allclose(track.position[~lost], [p for p, _ in truth], atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(np.abs(np.sum(track.quaternion[~lost] * [q for _, q in truth], axis=1)), 1.0,
                                   atol=1e-6)
    rows = np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding="utf-8")
    np.testing.assert_allclose(rows["latency_s"], 0.004, atol=1e-6)  # Motive's own transmit minus mid-exposure
    np.testing.assert_allclose(rows["mean_error_m"][rows["valid"] == 1], 0.0002, rtol=1e-5)
    # on our clock: never later than arrival minus latency, and Motive's own spacing kept (the offset only
    # falls, as less delayed packets come), never a packet's own delay
    per_frame = rows["received"] - rows["latency_s"]
    assert np.all(rows["t"] <= per_frame + 1e-9)
    offset = rows["t"] - rows["motive_time"]
    assert np.all(np.diff(offset) <= 1e-6) and per_frame.max() - rows["t"].max() < 0.05  # ticks: 0.1 us


def test_the_clock_map_takes_the_least_delayed_recent_packet() -> None:
    from mmtrack.testbed.natnet import ClockMap

    rng = np.random.default_rng(0)
    clock = ClockMap(window_s=2.0)
    true_offset = 1234.5
    offsets = []
    for k in range(1200):  # 10 s at 120 Hz, each packet 0.1-20 ms late, a few 50 ms late
        transmit = k / 120
        delay = 1e-4 + rng.exponential(0.003) + (0.05 if k % 97 == 0 else 0.0)
        offsets.append(clock.offset(true_offset + transmit + delay, true_offset + delay))
    offsets = np.array(offsets[240:]) - true_offset  # once a whole window has been seen
    assert np.all(offsets >= 1e-4) and np.all(offsets < 1e-4 + 0.001)  # the floor, not a packet's delay


def test_no_server_is_one_line(tmp_path: Path) -> None:
    import socket

    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # a port that receives and never answers
    client = NatNetClient(server="127.0.0.1", command_port=silent.getsockname()[1], local="127.0.0.1",
                          timeout_s=0.3)
    with pytest.raises(NatNetError, match=r"no server answered within 0.3 s"):
        client.connect()
    silent.close()


def test_the_mocap_command_records_until_its_time_is_up(tmp_path: Path, capsys) -> None:
    import threading

    from mmtrack.cli import main

    out = tmp_path / "natnet.csv"
    with SimulatedMotive(_bodies(), version=(4, 1, 0, 0), faults={5: "junk"}, seed=1) as motive:
        streaming = threading.Thread(target=motive.stream, args=(1.0,))
        streaming.start()
        code = main(["testbed", "mocap", "--server", "127.0.0.1", "--command-port", str(motive.port),
                     "--local", "127.0.0.1", "--seconds", "0.5", "--out", str(out)])
        streaming.join()
    assert code == 0
    captured = capsys.readouterr()
    assert "NatNet 4.1; rigid bodies: assembly (1), plate (2)" in captured.err
    assert "dropped 0 cut short and 1 malformed" in captured.err  # a drop is a warning line
    frames = len(load_tracks(out)["plate"])
    assert 0.3 * 120 < frames < 0.7 * 120  # half a second of a 120 Hz stream
