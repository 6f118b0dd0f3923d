"""The rail driver against a simulated GRBL 1.1 controller on a pseudo-terminal, byte for byte."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mmtrack.testbed.rail import GrblRail, RailError
from mmtrack.testbed.simulated_rail import SimulatedGrbl


@pytest.fixture()
def grbl():
    with SimulatedGrbl(max_travel_mm=1500.0, homing_rate_mm_min=30000.0) as controller:
        yield controller


def test_home_then_a_move_at_the_feed_rate(grbl: SimulatedGrbl) -> None:
    with GrblRail(grbl.port, travel=(0.0, 1.5)) as rail:
        assert rail.banner.startswith("Grbl 1.1")
        rail.home()
        assert rail.status().state == "Idle" and rail.status().position == 0.0
        start = time.monotonic()
        rail.move_to(0.20, speed=0.5)  # 20 cm at 50 cm/s: 0.4 s
        samples = rail.wait(timeout=5.0)
        elapsed = time.monotonic() - start
        assert abs(samples[-1].position - 0.20) < 1e-6 and samples[-1].state == "Idle"
        positions = np.array([s.position for s in samples])
        assert np.all(np.diff(positions) >= 0) and len(samples) > 5  # the rail's own record of the motion
        assert elapsed > 0.35  # 0.4 s of motion (upper bound left to the speed check: a busy machine polls late)
        moving = [s for s in samples if s.state == "Run"]
        speeds = np.diff([s.position for s in moving]) / np.diff([s.t for s in moving])
        assert abs(np.median(speeds) - 0.5) < 0.1
    assert "G90 G21" in grbl.lines_seen and "G1 X200.000 F30000.0" in grbl.lines_seen


def test_motion_before_homing_is_refused_with_grbls_reason(grbl: SimulatedGrbl) -> None:
    with GrblRail(grbl.port) as rail, pytest.raises(RailError, match="error 9: G-code locked out"):
        rail.move_to(0.1, 0.1)


def test_a_target_outside_the_travel_is_refused_before_it_is_sent(grbl: SimulatedGrbl) -> None:
    with GrblRail(grbl.port, travel=(0.0, 1.5)) as rail:
        rail.home()
        with pytest.raises(RailError, match="outside the rail's travel 0-1.5 m"):
            rail.move_to(1.8, 0.1)
    assert not any("X1800" in line for line in grbl.lines_seen)


def test_the_controllers_soft_limit_alarm_is_raised_and_cleared(grbl: SimulatedGrbl) -> None:
    with GrblRail(grbl.port, travel=(0.0, 2.0)) as rail:  # the file says 2 m, the controller knows 1.5
        rail.home()
        rail.move_to(1.8, 0.5)
        with pytest.raises(RailError, match="alarm 2: soft limit"):
            rail.wait(timeout=2.0)
        with pytest.raises(RailError, match="locked out"):
            rail.move_to(0.1, 0.5)
        rail.unlock()
        rail.move_to(0.05, 0.5)
        assert abs(rail.wait(timeout=2.0)[-1].position - 0.05) < 1e-6


def test_a_hard_limit_mid_move_then_a_reset_and_homing_again(grbl: SimulatedGrbl) -> None:
    with GrblRail(grbl.port) as rail:
        rail.home()
        rail.move_to(1.0, 0.2)
        time.sleep(0.2)
        grbl.trigger_alarm()
        with pytest.raises(RailError, match="alarm 1: hard limit"):
            rail.wait(timeout=2.0)
        stopped = grbl.position
        time.sleep(0.1)
        assert grbl.position == stopped  # the carriage stopped where the switch tripped
        rail.reset()
        rail.home()
        assert rail.status().position == 0.0


def test_a_lost_reply_times_out_in_one_line_and_the_next_command_works(grbl: SimulatedGrbl) -> None:
    with GrblRail(grbl.port, timeout=0.3) as rail:
        rail.home()
        grbl.drop_next_reply = True
        start = time.monotonic()
        with pytest.raises(RailError, match=r"no reply \(to 'G90 G21'\) within 0.3 s"):
            rail.move_to(0.1, 0.5)
        assert time.monotonic() - start < 1.0  # never a hang on a silent controller
        rail.command("G90 G21")
        rail.move_to(0.1, 0.5)
        assert abs(rail.wait(timeout=2.0)[-1].position - 0.1) < 1e-6


def test_a_port_that_is_not_there(tmp_path) -> None:
    with pytest.raises(RailError, match="cannot open the rail controller"):
        GrblRail(str(tmp_path / "ttyACM9"))
