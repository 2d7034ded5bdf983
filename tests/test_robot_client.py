"""`cofact-client robot --robot.type=TYPE ...`: any lerobot Robot on the client runtime's robot loop, shown on the
fake PiPer through lerobot's plugin (the real piper-sdk on python-can's virtual bus, the fake-frames camera) against
a real cofact-serve on loopback; and the robot loop's generic safety filter on its own."""

import json
import subprocess
import sys
import uuid

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cofact_client.runtime.action_limits import ActionLimits, LimitFilter

CAMERAS = ("--robot.cameras={top: {type: cofact_fake, width: 64, height: 48, fps: 30}, "
           "wrist: {type: cofact_fake, width: 64, height: 48, fps: 30, view: wrist}}")
TASK = "pick the red cube into the yellow plate"


def robot_command_is_installed():
    from cofact_client import cli

    # an entry point: a checkout installed before it existed needs `pip install -e .` again
    assert "robot" in cli.subcommands(), "the cofact-client robot entry point is not installed (pip install -e .)"


def run_in_process(*args):
    from cofact_client import cli

    robot_command_is_installed()
    with pytest.raises(SystemExit) as exited:
        cli.main(["robot", *args])
    return exited.value.code


@pytest.mark.slow
def test_a_lerobot_robot_runs_at_the_rate_through_the_safety_filter_to_the_can_bus(server, tmp_path, capsys):
    from cofact_piper.fake_piper import FakePiper
    from cofact_piper.tasks import HOME_POSE

    channel = f"vcan-{uuid.uuid4().hex[:8]}"  # the SDK keeps one instance per CAN name
    # 5 Hz: the tiny checkpoint's 10-action chunk lasts 2 s, longer than a loaded 2-core machine's round trip (at
    # 10 Hz a 1.1 s reply is all in the past when it comes); at most 0.02 per entry per step, the PiPer's own 0.1
    steps, hz, max_speed = 30, 5.0, 0.1
    with FakePiper(channel, initial_joints=HOME_POSE[0]) as fake:
        code = run_in_process("--robot.type=cofact_piper", f"--robot.can_name={channel}", "--robot.virtual=true",
                              CAMERAS, "--task", TASK, "--port", str(server.port), "--max-steps", str(steps),
                              "--hz", str(hz), "--max-speed", str(max_speed), "--record", str(tmp_path),
                              "--action-deadline-s", "5")
        bus = np.array([joints for _, joints in fake.joint_targets])
        assert fake.enabled and fake.disable_count == 0  # disconnect held the arm, never de-powered it
    assert code == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["robot"] == "cofact_piper" and report["instruction"] == TASK
    assert report["action_keys"] == [f"joint_{i}.pos" for i in range(1, 7)] + ["gripper.pos"]
    # every tick either executed a policy action or says why it held; each executed one was sent
    held = report["waiting_for_first_chunk"] + report["held_for_stale_actions"] + report["held_for_stale_feedback"]
    assert report["steps"] == steps and report["policy_commands"] + held == steps
    assert report["chunks"] >= 1 and report["policy_commands"] > 0
    assert report["commands_sent"] == report["policy_commands"]
    assert report["limited_commands"] > 0  # the tiny checkpoint's targets are far from home: the rate limit bit
    records = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    assert len(records) == report["policy_commands"]
    commands = np.array([r["command"] for r in records])
    # each command is at most max_speed / hz from the one before it, or after a held tick from the measured position
    for before, r in zip([None, *records], records, strict=False):
        start = before["command"] if before and before["step"] == r["step"] - 1 else r["state"]
        assert np.abs(np.subtract(r["command"], start)).max() <= max_speed / hz + 1e-9, r
    # the actions reached the virtual CAN bus (and the disconnect's hold after them), each step within the limit
    assert len(bus) >= report["policy_commands"]
    assert np.abs(np.diff(np.vstack([HOME_POSE[0], bus]), axis=0)).max() <= max_speed / hz + 2e-3  # + SDK rounding
    on_bus = [np.abs(bus - c[:6]).max(axis=1).min() for c in commands]  # each command's nearest joint target
    assert max(on_bus) <= 2e-3  # every command the loop sent is on the bus (holds go between them)
    # the rate held: never faster than hz (a loop without pacing would be), slower only within a generous margin
    ticks = [r["step"] for r in records]
    period = (records[-1]["t"] - records[0]["t"]) / max(ticks[-1] - ticks[0], 1)
    assert 0.9 / hz <= period <= 4.0 / hz, period


def run_client(*args, timeout=300):
    robot_command_is_installed()
    return subprocess.run([sys.executable, "-m", "cofact_client.cli", "robot", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_the_fake_piper_plugin_runs_from_the_command_line_and_a_bad_type_is_one_line(server, tmp_path):
    done = run_client("--robot.type=cofact_piper", "--robot.fake_arm=true", f"--robot.can_name=vcan-{uuid.uuid4().hex[:8]}",
                      CAMERAS, "--task", TASK, "--port", str(server.port), "--max-steps", "20", "--mode", "none",
                      "--hz", "5", "--action-deadline-s", "5")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout[done.stdout.index("{"):])
    assert report["steps"] == 20 and report["commands_sent"] == report["policy_commands"] > 0
    assert report["applied"] == {"mode": "none", "gamma": 0.0, "beta": 0.0}
    bad = run_client("--robot.type=no_such_arm", "--task", TASK, "--port", str(server.port))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    line, = bad.stderr.strip().splitlines()  # one line, which lists the types lerobot and the plugins offer
    assert line.startswith("cofact-client robot: --robot.type=no_such_arm is not a robot type lerobot knows here; "
                           "known: ")
    known = line.split("known: ")[1].split(", ")
    assert {"cofact_piper", "so101_follower", "koch_follower"} <= set(known)


@pytest.mark.slow
@pytest.mark.parametrize("flags, expected", [
    (["--robot.type=cofact_piper", "--robot.max_joint_speed=fast"], "`robot.max_joint_speed`: Couldn't parse 'fast'"),
    (["--robot.type=cofact_piper", "--robot.no_such_field=1"], "unrecognized arguments: --robot.no_such_field=1"),
    (["--robot.type=cofact_piper", "--bogus"], "unrecognized argument '--bogus'"),
    ([], "no --robot.type; known: "),
])
def test_a_robot_flag_mistake_is_one_line_before_any_connection(flags, expected, capsys):
    from cofact_server.serving.launch import free_port

    code = run_in_process(*flags, "--task", TASK, "--port", str(free_port()), "--wait-s", "0.1")
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"cofact-client robot: {expected}") and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
@pytest.mark.parametrize("cameras, expected", [
    ("top", "cofact_piper: the server wants 2 camera images (observation/image, observation/wrist_image); the robot "
            "has 1 (top)"),
    ("top,side", "cofact_piper: cofact_piper has no camera side; its cameras: top, wrist"),
])
def test_a_robot_that_does_not_fit_the_servers_checkpoint_is_one_line_before_it_connects(server, cameras, expected,
                                                                                         capsys):
    code = run_in_process("--robot.type=cofact_piper", "--robot.can_name=nocan9", CAMERAS, "--cameras", cameras,
                          "--task", TASK, "--port", str(server.port))
    err = capsys.readouterr().err
    assert code == 2 and err == f"cofact-client robot: {expected}\n"  # not "no CAN interface": it never connected


class SteppedClock:
    """Each reading of the clock moves it on by `step` seconds (a get_observation takes one step)."""

    def __init__(self, step=0.01):
        self.t, self.step = 1000.0, step

    def __call__(self):
        self.t += self.step
        return self.t


@pytest.mark.slow
def test_a_lerobot_robots_observation_that_fails_or_is_slow_is_stale_feedback_and_sends_nothing():
    import time

    from lerobot.robots.utils import make_robot_from_config

    from cofact_client.runtime.robot_loop import LoopConfig, LoopReport
    from cofact_client.runtime.safe_robot import SafeRobot, WireLayout
    from cofact_piper.fake_piper import FakePiper
    from cofact_piper.tasks import HOME_POSE
    from cofact_robot.lerobot_robot import LerobotRobot, declared_limits
    from lerobot_camera_cofact_fake import CofactFakeCameraConfig
    from lerobot_robot_cofact_piper import CofactPiperConfig

    channel = f"vcan-{uuid.uuid4().hex[:8]}"
    cams = {"top": CofactFakeCameraConfig(width=64, height=48), "wrist": CofactFakeCameraConfig(width=64, height=48)}
    with FakePiper(channel, initial_joints=HOME_POSE[0]) as fake:
        robot = make_robot_from_config(CofactPiperConfig(can_name=channel, virtual=True, cameras=cams))
        robot.connect()
        try:
            clock = SteppedClock()
            environment = LerobotRobot(robot, clock=clock)
            assert environment.cameras == ("top", "wrist") and environment.action_dims == 7
            limits = declared_limits(robot, max_speed=0.5)  # the plugin's joint_limits, as lerobot's arms declare
            assert limits.low[1] == 0.0 and limits.high[1] == 3.14 and limits.high[6] == 0.07
            wire = WireLayout({"top": "observation/image", "wrist": "observation/wrist_image"}, "observation/state",
                              "prompt", 8, 32)
            report = LoopReport()
            safe = SafeRobot(environment, LimitFilter(limits), LoopConfig("pick", wire), report, clock=clock)
            obs = safe.observation()
            assert obs["observation/image"].shape == (32, 32, 3) and obs["observation/state"].shape == (8,)
            np.testing.assert_allclose(obs["observation/state"][:6], HOME_POSE[0], atol=0.02)
            before = len(fake.joint_targets)
            safe.apply_action(np.append(HOME_POSE[0], 0.0) + 1.0)  # far: one step of 0.5 rad/s x 0.1 s
            time.sleep(0.05)
            assert len(fake.joint_targets) == before + 1
            assert np.abs(fake.joint_targets[-1][1] - HOME_POSE[0]).max() <= 0.05 + 2e-3
            clock.step = 0.3  # an observation that takes longer than the feedback deadline (0.25 s)
            assert safe.observation() is None and report.held_for_stale_feedback == 1
            clock.step = 0.01
            assert safe.observation() is not None  # fresh again
        finally:
            robot.disconnect()  # which holds: its target reaches the bus soon after
        time.sleep(0.05)
        held = len(fake.joint_targets)
        assert safe.observation() is None and report.held_for_stale_feedback == 2  # a failing get_observation
        time.sleep(0.05)
        assert len(fake.joint_targets) == held  # nothing was sent on either stale tick
    assert report.commands_sent == 1


DT = 0.1
wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e6, 1e6))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(wild, min_size=3, max_size=3), min_size=1, max_size=30),
       st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_the_generic_filter_keeps_every_command_inside_the_limits_and_the_speed(targets, start):
    limits = ActionLimits(np.array([-1.0, 0.0, -np.inf]), np.array([1.0, 2.0, np.inf]), np.array([0.5, 1.0, 2.0]))
    f = LimitFilter(limits)
    measured = np.clip(np.array(start), limits.low, limits.high)
    previous = measured
    for target in targets:
        safe = f.limit(np.array(target), measured, DT)
        assert np.isfinite(safe.target).all()
        assert (safe.target >= limits.low).all() and (safe.target <= limits.high).all()
        assert (np.abs(safe.target - previous) <= limits.max_speed * DT + 1e-9).all()
        if not np.isfinite(target).all():
            assert safe.limited and np.array_equal(safe.target, previous)  # not followed: stays where it was
        previous = safe.target


def test_the_generic_filter_follows_a_reachable_target_and_reanchors_at_the_measured_position():
    f = LimitFilter(ActionLimits.unbounded(2, max_speed=1.0))
    here = np.array([0.3, -0.2])
    safe = f.limit(here + 0.05, here, DT)
    assert not safe.limited and np.allclose(safe.target, here + 0.05)
    safe = f.limit(here + 5.0, here, DT)  # far: one step of max_speed * dt from the previous command
    assert safe.limited and np.allclose(safe.target, here + 0.15)
    f.reanchor()
    assert np.allclose(f.limit(here + 5.0, here, DT).target, here + 0.1)  # measured from the robot again
    with pytest.raises(ValueError, match="each low must be <= its high"):
        ActionLimits(np.array([1.0]), np.array([0.0]), np.array([1.0]))
