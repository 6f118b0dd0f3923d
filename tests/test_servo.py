"""The AX-12A driver against a simulated servo on a pseudo-terminal (Protocol 1.0, byte for byte)."""

from __future__ import annotations

import math

import pytest

from mmtrack.testbed.servo import (
    PRESENT_POSITION,
    RADIANS_PER_UNIT,
    AX12Servo,
    ServoError,
    angle_to_units,
    speed_to_units,
)
from mmtrack.testbed.simulated_servo import SimulatedAX12, checksum


@pytest.fixture
def servo():
    device = SimulatedAX12(servo_id=1)
    driver = AX12Servo(device.port, servo_id=1)
    try:
        yield device, driver
    finally:
        driver.close()
        device.close()


def test_checksum_of_a_known_packet() -> None:
    # the ROBOTIS manual's example: PING of ID 1 is FF FF 01 02 01 FB
    assert checksum(bytes([0x01, 0x02, 0x01])) == 0xFB


def test_ping_reads_the_model(servo) -> None:
    device, driver = servo
    assert driver.open() == 12
    assert device.packets_seen == 2  # the SDK's Protocol 1.0 ping: a PING, then a READ of the model number


def test_move_to_an_angle(servo) -> None:
    device, driver = servo
    driver.open()
    driver.enable()
    target = math.radians(20.0)
    driver.move_to(target, speed=2.0)
    final = driver.wait(timeout=3.0)
    # the goal is a whole unit, and an AX-12A stops within its compliance margin (1 unit) of it
    assert abs(final - target) <= 2 * RADIANS_PER_UNIT
    assert int.from_bytes(device.table[30:32], "little") == angle_to_units(target)
    assert int.from_bytes(device.table[32:34], "little") == speed_to_units(2.0)


def test_sweep_moves_monotonically_at_the_commanded_speed(servo) -> None:
    _, driver = servo
    driver.open()
    driver.enable()
    samples = driver.sweep(math.radians(-5), math.radians(5), speed=0.5)
    angles = [a for _, a in samples]
    assert all(b >= a - 1e-9 for a, b in zip(angles, angles[1:], strict=False))
    assert abs(angles[-1] - math.radians(5)) <= 2 * RADIANS_PER_UNIT
    # the servo's own record: 10 deg at 0.5 rad/s takes ~0.35 s (speed quantised to 0.0116 rad/s)
    moving = [t for t, a in samples if math.radians(-4) < a < math.radians(4)]
    rate = math.radians(8) / (moving[-1] - moving[0])
    assert 0.3 < rate < 0.7


def test_a_corrupted_reply_is_tried_again_and_a_broken_link_reported(servo) -> None:
    device, driver = servo
    driver.open()
    device.corrupt_replies = 1
    assert driver.read(PRESENT_POSITION) == 512 and driver.retries == 1  # one bad checksum: read again
    device.corrupt_replies = AX12Servo.ATTEMPTS
    with pytest.raises(ServoError, match="servo 1 read 36"):
        driver.read(PRESENT_POSITION)
    assert driver.retries == AX12Servo.ATTEMPTS  # two more retries, then the error
    assert driver.read(PRESENT_POSITION) == 512  # the link recovers


def test_no_servo_with_that_id(servo) -> None:
    device, _ = servo
    other = AX12Servo(device.port, servo_id=7)
    try:
        with pytest.raises(ServoError, match="servo 7 ping"):
            other.open()
    finally:
        other.close()


def test_out_of_range_commands_are_refused_before_sending(servo) -> None:
    device, driver = servo
    driver.open()
    seen = device.packets_seen
    with pytest.raises(ServoError, match="outside the AX-12A's"):
        driver.move_to(math.radians(170), 1.0)
    with pytest.raises(ServoError, match="speed"):
        driver.move_to(0.0, 50.0)
    assert device.packets_seen == seen


def test_missing_port() -> None:
    with pytest.raises(ServoError, match="cannot open"):
        AX12Servo("/dev/no-such-dynamixel").open()
