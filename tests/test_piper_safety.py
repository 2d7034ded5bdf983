"""The PiPer safety layer: no sequence of policy outputs gets a command outside the limits."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cofact_piper.arm import GRIPPER_RANGE, JOINT_LIMITS
from cofact_piper.safety import SafetyFilter, SafetyLimits

DT = 0.1
wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e6, 1e6), st.just(0.0))
action = st.tuples(st.lists(wild, min_size=6, max_size=6), wild)


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(st.lists(action, min_size=1, max_size=40), st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_no_policy_output_leaves_the_limits_or_exceeds_the_speed(actions, start_offsets):
    limits = SafetyLimits()
    f = SafetyFilter(limits)
    measured = np.clip(np.mean(JOINT_LIMITS, axis=1) + np.array(start_offsets), limits.joint_low, limits.joint_high)
    previous_j, previous_g = measured, 0.03
    for joints, gripper in actions:
        cmd = f.joint_command(np.array(joints), gripper, measured, 0.03, DT)
        assert np.isfinite(cmd.joints).all() and np.isfinite(cmd.gripper)
        assert (cmd.joints >= limits.joint_low - 1e-12).all() and (cmd.joints <= limits.joint_high + 1e-12).all()
        assert GRIPPER_RANGE[0] <= cmd.gripper <= GRIPPER_RANGE[1]
        assert np.abs(cmd.joints - previous_j).max() <= limits.max_joint_speed * DT + 1e-9
        assert abs(cmd.gripper - previous_g) <= limits.max_gripper_speed * DT + 1e-9
        previous_j, previous_g = cmd.joints, cmd.gripper


def test_nan_target_keeps_the_arm_where_it_is():
    f = SafetyFilter()
    here = np.array([0.1, 1.0, -1.0, 0.2, 0.1, 0.0])
    cmd = f.joint_command(np.full(6, np.nan), np.nan, here, 0.02, DT)
    np.testing.assert_allclose(cmd.joints, here)
    assert cmd.gripper == 0.02 and cmd.limited


def test_sign_flip_is_rate_limited_and_converges():
    f = SafetyFilter()
    here = np.array([0.0, 1.0, -1.0, 0.0, 0.0, 0.0])
    target = -here + np.array([0, 2.0, 0, 0, 0, 0])  # j2 stays inside [0, 3.14]
    cmd = None
    for _ in range(100):
        cmd = f.joint_command(target, 0.07, here, 0.0, DT)
    np.testing.assert_allclose(cmd.joints, np.clip(target, f.limits.joint_low, f.limits.joint_high), atol=1e-9)
    assert abs(cmd.gripper - GRIPPER_RANGE[1]) < 1e-12


def test_reanchor_measures_from_the_arm_after_a_hold():
    f = SafetyFilter()
    f.joint_command(np.zeros(6) + 0.5, 0.0, np.zeros(6) + [0, 0.5, -0.5, 0, 0, 0], 0.0, DT)
    f.reanchor()
    measured = np.array([0.3, 1.2, -0.8, 0.1, 0.1, 0.1])
    cmd = f.joint_command(measured + 1.0, 0.0, measured, 0.0, DT)
    assert np.abs(cmd.joints - np.clip(measured, f.limits.joint_low, f.limits.joint_high)).max() <= 0.05 + 1e-9
