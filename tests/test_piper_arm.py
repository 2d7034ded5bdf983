"""PiperArm through the real piper_sdk, against FakePiper answering the PiPer CAN protocol on a virtual bus."""

import itertools
import math
import time
import uuid

import numpy as np
import pytest

from cofact_piper.arm import ArmError
from cofact_piper.fake_piper import FakePiper
from cofact_piper.piper_arm import PiperArm

POSE = np.array([0.3, 1.2, -0.8, 0.5, -0.4, 1.0])
GRIPPER = 0.0425
TARGET = np.array([-0.2, 0.9, -1.1, -0.3, 0.25, -0.6])
RAD_PER_MILLIDEG = math.radians(0.001)  # the SDK's joint resolution
# piper_sdk 0.6.2 still opens its buses with python-can's deprecated 'bustype' argument
pytestmark = pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning")
_channel_numbers = itertools.count()


def unique_channel() -> str:
    # C_PiperInterface_V2 is a singleton per CAN name, so every test gets its own name.
    return f"piper-test-{next(_channel_numbers)}-{uuid.uuid4().hex[:8]}"


def wait_until(predicate, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def connected_arm(channel: str) -> PiperArm:
    arm = PiperArm(channel, virtual=True)
    arm.connect()
    return arm


@pytest.fixture
def rig():
    channel = unique_channel()
    fake = FakePiper(channel, initial_joints=POSE, initial_gripper=GRIPPER).start()
    arm = connected_arm(channel)
    assert wait_until(lambda: arm.state().stamp > 0), "no feedback from the fake arm"
    yield fake, arm
    arm.close()
    fake.stop()


def test_feedback_is_converted_to_radians_and_metres(rig):
    fake, arm = rig
    state = arm.state()
    np.testing.assert_allclose(state.joints, fake.joints, atol=RAD_PER_MILLIDEG)
    np.testing.assert_allclose(state.joints, POSE, atol=RAD_PER_MILLIDEG)
    assert state.gripper == pytest.approx(GRIPPER, abs=1e-6)
    assert state.ok and not state.enabled and state.error_code == 0


def test_stamp_is_zero_before_feedback_and_fresh_after():
    channel = unique_channel()
    fake = FakePiper(channel, initial_joints=POSE, initial_gripper=GRIPPER)
    arm = connected_arm(channel)
    try:
        before = arm.state()
        assert before.stamp == 0.0
        assert np.all(before.joints == 0.0) and before.gripper == 0.0 and not before.enabled
        with pytest.raises(ArmError, match="no joint feedback"):
            arm.hold()  # holding "zeros" would be a large move
        fake.start()
        assert wait_until(lambda: arm.state().stamp > 0)
        first = arm.state()
        assert 0.0 <= time.monotonic() - first.stamp < 0.1
        np.testing.assert_allclose(first.joints, POSE, atol=RAD_PER_MILLIDEG)
        assert wait_until(lambda: arm.state().stamp > first.stamp + 0.02), "stamp does not advance"
    finally:
        arm.close()
        fake.stop()


def test_enable_reports_all_joints_enabled(rig):
    fake, arm = rig
    assert not fake.enabled
    arm.enable(timeout_s=2.0)
    assert fake.enabled and arm.state().enabled
    assert fake.disable_count == 0


def test_enable_times_out_when_no_arm_answers():
    arm = connected_arm(unique_channel())
    try:
        start = time.monotonic()
        with pytest.raises(ArmError, match="did not report enabled within 0.3 s"):
            arm.enable(timeout_s=0.3)
        assert 0.3 <= time.monotonic() - start < 1.0
    finally:
        arm.close()


def test_joint_and_gripper_commands_round_trip(rig):
    fake, arm = rig
    arm.enable(timeout_s=2.0)
    arm.command(TARGET, 0.031)
    assert wait_until(lambda: fake.joint_targets and fake.gripper_targets)
    np.testing.assert_allclose(fake.joint_targets[-1][1], TARGET, atol=1e-3)
    assert fake.gripper_targets[-1][1] == pytest.approx(0.031, abs=1e-5)
    assert fake.motion_frames == 5  # 0x151 mode, 0x155-0x157 joints, 0x159 gripper
    # the fake moves there (at most 3 rad/s) and the feedback shows it
    assert wait_until(lambda: np.allclose(arm.state().joints, TARGET, atol=1e-3)
                      and abs(arm.state().gripper - 0.031) < 1e-5)
    np.testing.assert_allclose(fake.joints, TARGET, atol=1e-3)
    assert fake.disable_count == 0


def test_command_rejects_non_finite_and_misshaped_targets(rig):
    fake, arm = rig
    with pytest.raises(ArmError, match="non-finite"):
        arm.command(np.array([0.0, 0.5, np.nan, 0.0, 0.0, 0.0]), 0.01)
    with pytest.raises(ArmError, match="non-finite"):
        arm.command(POSE, math.inf)
    with pytest.raises(ArmError, match="6 joint targets"):
        arm.command(POSE[:5], 0.01)
    time.sleep(0.05)
    assert fake.motion_frames == 0


def test_hold_commands_the_measured_position_and_stops_motion():
    channel = unique_channel()
    fake = FakePiper(channel, max_joint_speed=0.5, initial_joints=POSE, initial_gripper=GRIPPER).start()
    arm = connected_arm(channel)
    try:
        arm.enable(timeout_s=2.0)
        far = POSE + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])  # a one-second move at 0.5 rad/s
        arm.command(far, GRIPPER)
        assert wait_until(lambda: arm.state().joints[0] > POSE[0] + 0.1)
        measured = arm.state()
        arm.hold()
        assert wait_until(lambda: len(fake.joint_targets) == 2)
        hold_target = fake.joint_targets[-1][1]
        np.testing.assert_allclose(hold_target, measured.joints, atol=0.01)
        assert fake.gripper_targets[-1][1] == pytest.approx(measured.gripper, abs=1e-5)
        time.sleep(0.2)
        np.testing.assert_allclose(fake.joints, hold_target, atol=1e-3)
        assert fake.joints[0] < far[0] - 0.2
        assert fake.disable_count == 0
    finally:
        arm.close()
        fake.stop()


def test_emergency_stop_reaches_the_arm_and_shows_in_error_code(rig):
    fake, arm = rig
    arm.enable(timeout_s=2.0)
    arm.emergency_stop()
    assert wait_until(lambda: fake.estopped)
    assert wait_until(lambda: arm.state().error_code == 0x01 << 16)  # arm_status EMERGENCY_STOP
    assert fake.disable_count == 0


def test_no_method_ever_depowers_the_arm(rig):
    fake, arm = rig
    arm.enable(timeout_s=2.0)
    arm.command(TARGET, 0.02)
    arm.hold()
    arm.state()
    arm.emergency_stop()
    arm.hold()
    arm.close()
    time.sleep(0.05)
    assert fake.motion_frames > 0 and fake.estopped
    assert fake.disable_count == 0 and fake.enabled


def test_ok_turns_false_soon_after_feedback_stops(rig):
    fake, arm = rig
    assert wait_until(lambda: arm.state().ok)
    fake.pause_feedback(True)
    paused_at = time.monotonic()
    # the SDK samples its frame rate every 50 ms and reports not-ok after 5 samples of zero: about 0.3-0.4 s
    assert wait_until(lambda: not arm.state().ok, timeout_s=2.0)
    assert 0.2 <= time.monotonic() - paused_at < 1.0
    stale = arm.state().stamp
    time.sleep(0.05)
    assert arm.state().stamp == stale
    fake.pause_feedback(False)
    assert wait_until(lambda: arm.state().ok, timeout_s=1.0)
    assert arm.state().stamp > stale


def test_ok_turns_false_while_commanding_a_silent_arm(rig):
    fake, arm = rig
    arm.enable(timeout_s=2.0)
    fake.pause_feedback(True)
    deadline = time.monotonic() + 2.0
    while arm.state().ok and time.monotonic() < deadline:
        arm.command(POSE, GRIPPER)  # our own frames on the bus must not count as the arm being alive
        time.sleep(0.01)
    assert not arm.state().ok
    assert fake.motion_frames > 0


def test_error_code_propagates():
    channel = unique_channel()
    fake = FakePiper(channel, error_code=0x0102).start()  # joint 2 communication + joint 1 angle limit
    arm = connected_arm(channel)
    try:
        assert wait_until(lambda: arm.state().error_code == 0x0102)
        fake.set_error(0)
        assert wait_until(lambda: arm.state().error_code == 0)
        fake.set_error(0x2000)
        assert wait_until(lambda: arm.state().error_code == 0x2000)
    finally:
        arm.close()
        fake.stop()


def test_a_second_arm_on_the_same_can_name_reconnects():
    channel = unique_channel()
    fake = FakePiper(channel, initial_joints=POSE).start()
    try:
        first = connected_arm(channel)
        assert wait_until(lambda: first.state().stamp > 0)
        first.close()
        second = connected_arm(channel)  # the SDK hands back the same instance; its bus must reopen
        stamp_before = second.state().stamp
        assert wait_until(lambda: second.state().stamp > stamp_before + 0.02)
        second.enable(timeout_s=2.0)
        second.close()
    finally:
        fake.stop()


def test_a_missing_real_can_port_raises_arm_error():
    with pytest.raises(ArmError, match="no such CAN interface"):
        PiperArm(f"nocan-{uuid.uuid4().hex[:8]}")  # the real (socketcan) path checks /sys/class/net first
