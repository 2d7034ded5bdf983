"""The lerobot plugins for the PiPer against the real piper-sdk on python-can's virtual bus: the Robot
(every action through the safety layer, connect homes, disconnect holds and never de-powers), the leader
arm Teleoperator (reads the teaching arm's commands over CAN) and the fake-frames camera."""

import time
import uuid

import numpy as np
import pytest

from cofact_piper.arm import ArmError
from cofact_piper.fake_piper import FakeLeader, FakePiper, demonstration
from cofact_piper.tasks import HOME_POSE

pytestmark = pytest.mark.slow  # imports lerobot and moves a fake arm for a few seconds


@pytest.fixture
def channel():
    return f"vcan-{uuid.uuid4().hex[:8]}"  # the SDK keeps one instance per CAN name


def make_robot(channel, **kw):
    from lerobot.robots.utils import make_robot_from_config

    from lerobot_camera_cofact_fake import CofactFakeCameraConfig
    from lerobot_robot_cofact_piper import CofactPiperConfig

    cams = {"top": CofactFakeCameraConfig(width=64, height=48), "wrist": CofactFakeCameraConfig(width=64, height=48)}
    return make_robot_from_config(CofactPiperConfig(can_name=channel, virtual=True, cameras=cams, **kw))


def test_the_robot_homes_observes_and_limits_every_action(channel):
    with FakePiper(channel, max_joint_speed=3.0) as fake:
        robot = make_robot(channel, max_joint_speed=0.5)
        robot.connect()
        try:
            np.testing.assert_allclose(fake.joints, HOME_POSE[0], atol=0.02)  # homed on connect
            obs = robot.get_observation()
            assert obs["top"].shape == (48, 64, 3) and obs["wrist"].dtype == np.uint8
            assert set(robot.action_features) == {f"joint_{i}.pos" for i in range(1, 7)} | {"gripper.pos"}
            measured = np.array([obs[f"joint_{i}.pos"] for i in range(1, 7)])
            np.testing.assert_allclose(measured, HOME_POSE[0], atol=0.02)  # radians, as cofact-client piper
            far = {**{f"joint_{i}.pos": 2.0 for i in range(1, 7)}, "gripper.pos": 0.5, "joint_3.pos": -2.0}
            time.sleep(0.1)
            sent = robot.send_action(far)
            step = np.abs(np.array([sent[f"joint_{i}.pos"] for i in range(1, 7)]) - measured)
            assert step.max() <= 0.5 * 0.5 + 1e-6  # at most max_joint_speed x (the time since the last send, <= 0.5 s)
            assert robot.limited_commands == 1 and sent["gripper.pos"] <= 0.07
            time.sleep(0.05)
            np.testing.assert_allclose(fake.joint_targets[-1][1], [sent[f"joint_{i}.pos"] for i in range(1, 7)],
                                       atol=1e-4)  # what it returns is what the arm was sent
            with pytest.raises(ValueError, match="missing gripper.pos"):
                robot.send_action({f"joint_{i}.pos": 0.0 for i in range(1, 7)})
            fake.pause_feedback(True)
            time.sleep(0.4)
            before = len(fake.joint_targets)
            robot.send_action(far)
            time.sleep(0.05)
            assert len(fake.joint_targets) == before and robot.held_for_stale_feedback == 1  # stale: nothing sent
            fake.pause_feedback(False)
            time.sleep(0.1)
        finally:
            robot.disconnect()
        time.sleep(0.05)
        np.testing.assert_allclose(fake.joint_targets[-1][1], fake.joints, atol=0.02)  # held where it was
        assert fake.enabled and fake.disable_count == 0 and not fake.estopped


def test_the_robot_refuses_an_arm_that_reports_an_error_and_releases_the_port(channel):
    with FakePiper(channel, error_code=0x04):
        robot = make_robot(channel)
        with pytest.raises(ArmError, match="error status"):
            robot.connect()
        assert not robot.is_connected


def test_the_leader_arm_is_read_over_can_and_a_missing_one_is_one_clear_error(channel):
    from lerobot_teleoperator_cofact_piper import CofactPiperLeader, CofactPiperLeaderConfig

    teleop = CofactPiperLeader(CofactPiperLeaderConfig(can_name=channel, virtual=True, connect_timeout_s=0.3))
    with pytest.raises(ArmError, match=f"no leader arm on {channel}"):
        teleop.connect()
    trajectory = demonstration(HOME_POSE[0], [0.4, 1.0, -1.0, 0.1, 0.4, 0.2], seconds=2.0)
    with FakeLeader(channel, trajectory):
        teleop = CofactPiperLeader(CofactPiperLeaderConfig(can_name=channel, virtual=True, connect_timeout_s=5.0))
        teleop.connect()
        try:
            actions = []
            for _ in range(12):
                actions.append(teleop.get_action())
                time.sleep(0.1)
        finally:
            teleop.disconnect()
    joints = np.array([[a[f"joint_{i}.pos"] for i in range(1, 7)] for a in actions])
    assert joints[:, 0].max() > 0.2  # the leader went out toward the target ...
    lo, hi = trajectory[:, :6].min(axis=0) - 1e-3, trajectory[:, :6].max(axis=0) + 1e-3
    assert ((joints >= lo) & (joints <= hi)).all()  # ... along its trajectory, in radians
    assert {a["gripper.pos"] for a in actions} <= {0.06, 0.01}


def test_the_fake_camera_plays_back_recorded_frames_and_refuses_a_wrong_shape(tmp_path):
    from lerobot_camera_cofact_fake import CofactFakeCamera, CofactFakeCameraConfig

    frames = np.random.default_rng(0).integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    np.savez(tmp_path / "f.npz", frames=frames)
    cam = CofactFakeCamera(CofactFakeCameraConfig(width=64, height=48, fps=10, playback=str(tmp_path / "f.npz")))
    cam.connect()
    assert any((cam.read() == f).all() for f in frames)
    cam.disconnect()
    wrong = CofactFakeCamera(CofactFakeCameraConfig(width=640, height=480, playback=str(tmp_path / "f.npz")))
    with pytest.raises(ValueError, match=r"frames must be uint8 \[N, 480, 640, 3\], got uint8 \[3, 48, 64, 3\]"):
        wrong.connect()


@pytest.mark.parametrize("raise_it, expected", [
    ("ArmError('no leader arm on leader0: no joint commands on the bus within 1 s')",
     "no leader arm on leader0: no joint commands on the bus within 1 s"),
    ("FileExistsError(17, 'File exists', '{root}/piper_iv')",
     "{root}/piper_iv exists: pass --resume=true to add to that recording, or another --dataset.root"),
    ("FileExistsError(17, 'File exists', '{root}/empty')",
     "{root}/empty exists but holds no recorded episode (a start that failed): remove it, or pass another "
     "--dataset.root"),
])
def test_a_setup_mistake_in_lerobots_tools_is_one_line_and_exit_2(raise_it, expected, tmp_path):
    """What the plugins install for lerobot-record/-replay (cofact_piper/tool_errors.py): a mistake a person fixes
    ends the program in one line and exit 2; anything else keeps its traceback and exit 1."""
    import json
    import subprocess
    import sys

    for name, episodes in (("piper_iv", 2), ("empty", 0)):
        (tmp_path / name / "meta").mkdir(parents=True)
        (tmp_path / name / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes}))
    raise_it, expected = raise_it.format(root=tmp_path), expected.format(root=tmp_path)
    code = ("import sys; from cofact_piper import tool_errors; from cofact_piper.arm import ArmError; "
            "tool_errors.install(); sys.argv[0] = 'lerobot-record'; ")
    done = subprocess.run([sys.executable, "-c", code + f"raise {raise_it}"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and done.stderr == f"lerobot-record: {expected}\n", done.stderr
    bug = subprocess.run([sys.executable, "-c", code + "raise KeyError('a bug')"], capture_output=True, text=True,
                         timeout=60)
    assert bug.returncode == 1 and "Traceback" in bug.stderr and "KeyError: 'a bug'" in bug.stderr


def test_lerobot_record_without_can_names_every_missing_interface_and_leaves_no_folder(tmp_path):
    """No CAN adapter: lerobot connects the leader arm first, and its error alone named only that interface and
    suggested cofact-client's --fake-arm; the one line names both, with lerobot's own flags. lerobot-record had made
    the dataset folder before connecting, so the same command run again was refused (pass --resume=true); the
    folder of a start that recorded nothing is removed, and the rerun gives the same line."""
    import subprocess
    import sys
    from pathlib import Path

    root = tmp_path / "piper_iv"
    cmd = [str(Path(sys.executable).parent / "lerobot-record"), "--robot.type=cofact_piper", "--robot.can_name=nocan0",
           "--robot.cameras={top: {type: cofact_fake, width: 64, height: 48, fps: 10}}",
           "--teleop.type=cofact_piper_leader", "--teleop.can_name=nocan1", "--dataset.repo_id=local/piper_iv",
           f"--dataset.root={root}", "--dataset.single_task=pick", "--dataset.num_episodes=1", "--dataset.fps=10",
           "--dataset.push_to_hub=false", "--display_data=false", "--play_sounds=false"]
    expected = ("lerobot-record: no CAN interface nocan1 (--teleop.can_name), nocan0 (--robot.can_name) on this "
                "machine (see `ip link`); without the arms, --teleop.fake=demo and --robot.fake_arm=true play "
                f"simulated ones (nothing was recorded: the dataset folder {root} it had made is removed)")
    for _ in range(2):
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and done.stderr.strip().splitlines()[-1] == expected, done.stderr[-2000:]
        assert not root.exists()
        # torchcodec's loading tracebacks (about 40 lines where FFmpeg's libraries are missing) are one line
        assert "Traceback" not in done.stderr and "libtorchcodec loading traceback" not in done.stderr
        assert sum("torchcodec" in line for line in done.stderr.splitlines()) <= 1


def test_the_fake_top_and_wrist_cameras_are_two_views_of_one_scene():
    """They were the same picture with other noise (mean difference 0.002), so a policy trained on fake data could
    not tell the views apart: the wrist camera now sees the cube from close by, the gripper's fingers in view."""
    from cofact_piper.piper_settings import CameraSettings
    from lerobot_camera_cofact_fake import CofactFakeCamera, CofactFakeCameraConfig

    def red(frame):
        return int(((frame[..., 0] > 170) & (frame[..., 1] < 80)).sum())

    cams = [CofactFakeCamera(CofactFakeCameraConfig(width=128, height=96, view=v)) for v in ("top", "wrist")]
    for cam in cams:
        cam.connect()
    top, wrist = (cam.read().astype(float) / 255 for cam in cams)
    assert abs(top - wrist).mean() > 0.03
    assert red(wrist * 255) > 4 * red(top * 255) > 0  # the same red cube, magnified
    with pytest.raises(ValueError, match="view 'side', expected one of top, wrist"):
        CofactFakeCameraConfig(view="side")
    client_top, client_wrist = CameraSettings(fake=True).open()  # cofact-client piper --fake-cameras
    assert abs(client_top.read().astype(float) - client_wrist.read().astype(float)).mean() / 255 > 0.03
