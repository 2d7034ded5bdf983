"""cofact-client piper against the real server (tiny checkpoint), the real piper-sdk talking to a fake
arm on python-can's virtual bus, and recorded camera frames."""

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from cofact_client.metadata import ServerMetadata
from cofact_client.runtime.robot_loop import LoopConfig
from cofact_client.runtime.safe_robot import WireLayout
from cofact_piper import piper_cli
from cofact_piper.arm import JOINT_LIMITS
from cofact_piper.cameras import RecordedCamera
from cofact_piper.fake_piper import FakePiper
from cofact_piper.piper_robot import CAMERAS, piper_loop
from cofact_piper.safety import SafetyFilter, SafetyLimits

pytestmark = pytest.mark.slow


@pytest.fixture
def channel():
    return f"vcan-{uuid.uuid4().hex[:8]}"  # the SDK keeps one instance per CAN name


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    for name in ("top", "wrist"):
        np.savez(d / f"{name}.npz", frames=rng.integers(0, 256, (4, 480, 640, 3), dtype=np.uint8))
    return d


def cli_args(server, channel, recordings, *extra):
    p = argparse.ArgumentParser()
    piper_cli.add_arguments(p)
    return p.parse_args(["--task", "IV", "--port", str(server.port), "--can", channel, "--virtual-can",
                         "--camera-playback", str(recordings / "top.npz"), str(recordings / "wrist.npz"), *extra])


def within_limits(targets, limits=None, dt=0.1):
    limits = limits or SafetyLimits()
    joints = np.array([j for _, j in targets])
    assert (joints >= JOINT_LIMITS[:, 0] - 1e-3).all() and (joints <= JOINT_LIMITS[:, 1] + 1e-3).all()
    steps = np.abs(np.diff(joints, axis=0)).max() if len(joints) > 1 else 0.0
    assert steps <= limits.max_joint_speed * dt + 2e-3  # + the SDK's 0.001-degree rounding


def test_fifty_steps_at_10hz_reach_the_arm_inside_the_limits(server, channel, recordings, tmp_path, capsys):
    with FakePiper(channel) as fake:
        code = piper_cli.run(cli_args(server, channel, recordings, "--max-steps", "50", "--record", str(tmp_path)))
    assert code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["steps"] == 50 and report["chunks"] >= 2  # it replanned
    assert report["instruction"] == "pick the red cube into the yellow plate"
    # every tick either commands the arm or says why it held: the first ones while the first chunk's round trip
    # runs, later ones where a busy machine's replies come after the plan ran out; how many is the machine's
    # speed, which bench/bench_rtc.py --piper-runs measures (held ticks, round trip), not this test
    held = report["waiting_for_first_chunk"] + report["held_for_stale_actions"] + report["held_for_stale_feedback"]
    assert report["policy_commands"] + held == 50 and report["policy_commands"] > 0
    assert report["commands_sent"] >= report["policy_commands"]  # the policy's, after the homing ramp's
    assert len(fake.joint_targets) >= report["policy_commands"] and fake.enabled and fake.disable_count == 0
    within_limits(fake.joint_targets)
    steps = [json.loads(line) for line in (tmp_path / "steps.jsonl").read_text().splitlines()]
    assert len(steps) == report["policy_commands"] and all(len(s["command"]) == 6 for s in steps)
    assert "missed_deadlines" in capsys.readouterr().out


def test_dry_run_sends_no_motion_frame(server, channel, recordings):
    with FakePiper(channel) as fake:
        code = piper_cli.run(cli_args(server, channel, recordings, "--max-steps", "20", "--dry-run"))
    assert code == 0
    assert fake.motion_frames == 0 and not fake.joint_targets and fake.disable_count == 0


def test_refuses_to_start_when_the_arm_reports_an_error(server, channel, recordings, capsys):
    with FakePiper(channel, error_code=0x05) as fake:
        code = piper_cli.run(cli_args(server, channel, recordings, "--max-steps", "5"))
    assert code == 3 and "error status" in capsys.readouterr().err
    assert not fake.joint_targets


def test_sigint_stops_motion_and_holds_without_depowering(server, channel, recordings, capsys):
    with FakePiper(channel) as fake:
        timer = threading.Timer(2.5, lambda: os.kill(os.getpid(), signal.SIGINT))
        timer.start()
        code = piper_cli.run(cli_args(server, channel, recordings, "--max-steps", "600", "--no-home"))
        timer.join()
        time.sleep(0.1)
        last_t, last = fake.joint_targets[-1]
    assert code == 0
    assert '"stopped_by": "signal"' in capsys.readouterr().out
    np.testing.assert_allclose(last, fake.joints, atol=0.02)  # the last command: hold where it is
    assert fake.disable_count == 0 and not fake.estopped


class ClockedArm:
    """An arm in the loop's own (fake) time: it goes where it is commanded, and its feedback is stamped with
    the fake clock unless paused. Every target it receives is kept as (time, joints)."""

    def __init__(self, clock):
        self.clock, self.joints, self.gripper = clock, np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.0]), 0.0
        self.joint_targets: list[tuple[float, np.ndarray]] = []
        self.paused_at: float | None = None

    def pause_feedback(self, paused: bool) -> None:
        self.paused_at = self.clock() if paused else None

    def state(self):
        from cofact_piper.arm import ArmState

        stamp = self.paused_at if self.paused_at is not None else self.clock()
        return ArmState(self.joints.copy(), self.gripper, stamp, ok=True, enabled=True, error_code=0)

    def command(self, joints, gripper):
        self.joints, self.gripper = np.asarray(joints, dtype=np.float64).copy(), float(gripper)
        self.joint_targets.append((self.clock(), self.joints.copy()))

    def hold(self):
        self.command(self.joints, self.gripper)

    def connect(self):
        """Nothing to open."""

    def enable(self, timeout_s):
        """Always enabled."""

    def emergency_stop(self):
        raise AssertionError("no test here stops the arm")

    def close(self):
        """Nothing to release."""


class FakeTime:
    """The loop's clock and sleep: sleeping advances the clock at once. The request in flight is waited for
    first, so the server answers within the tick it was asked in; `at(t, fn)` runs fn once the clock passes t."""

    def __init__(self):
        self.t, self.loop, self._events = 1000.0, None, []
        self.start = self.t

    def __call__(self) -> float:
        return self.t

    def at(self, t: float, fn) -> None:
        self._events.append((self.start + t, fn))

    def sleep(self, dt: float) -> None:
        assert self.loop.broker.wait_idle(10)
        self.t += dt
        for event in [e for e in self._events if e[0] <= self.t]:
            self._events.remove(event)
            event[1]()


def make_loop(server_port, connect_timeout_s=2.0, **cfg):
    from cofact_client.websocket_policy import WebsocketPolicy

    time_ = FakeTime()
    arm = ClockedArm(time_)
    policy = WebsocketPolicy("127.0.0.1", server_port, connect_timeout_s=connect_timeout_s, recv_timeout_s=5.0)
    frames = np.random.default_rng(1).integers(0, 256, (2, 240, 320, 3), dtype=np.uint8)
    wire = WireLayout.from_metadata(ServerMetadata.from_wire(policy.get_server_metadata()), CAMERAS)
    loop = piper_loop(arm, RecordedCamera(frames), RecordedCamera(frames), policy,
                      LoopConfig(instruction="pick the red cube into the yellow plate", wire=wire, **cfg),
                      SafetyFilter(), clock=time_, sleep=time_.sleep)
    time_.loop = loop
    return loop, arm, time_, policy


def test_watchdog_holds_when_the_server_dies(tmp_path, launch_server):
    srv = launch_server(tmp_path)
    # connect_timeout_s: once the server is gone, each retry gives up at once
    loop, arm, time_, policy = make_loop(srv.port, connect_timeout_s=0.05, max_steps=40, action_deadline_s=0.6)
    killed = []

    def kill():
        assert loop.report.chunks >= 2
        srv.stop(signal.SIGKILL)
        killed.append(time_())

    time_.at(2.0, kill)
    report = loop.run()
    policy.close()
    assert killed and report.steps == 40
    # held within the action deadline plus one control period, then nothing more was sent
    recent = [t for t, _ in arm.joint_targets if t > killed[0]]
    assert recent and max(recent) <= killed[0] + 0.6 + 0.1 + 1e-9
    np.testing.assert_allclose(arm.joint_targets[-1][1], arm.joints, atol=0.02)
    assert report.held_for_stale_actions > 0 and report.policy_errors > 0


def test_stale_feedback_stops_commands_until_fresh_again(server):
    loop, arm, time_, policy = make_loop(server.port, max_steps=45)
    time_.at(1.5, lambda: arm.pause_feedback(True))
    time_.at(3.0, lambda: arm.pause_feedback(False))
    report = loop.run()
    policy.close()
    paused, resumed = time_.start + 1.5, time_.start + 3.0
    during = [t for t, _ in arm.joint_targets if paused + 0.25 + 0.15 < t < resumed]
    after = [t for t, _ in arm.joint_targets if t > resumed]
    assert [t for t, _ in arm.joint_targets if t < paused]  # commands before the pause
    assert not during  # nothing sent on stale feedback
    assert after  # commands resume once feedback is fresh
    assert report.held_for_stale_feedback >= 10


def test_piper_client_imports_no_torch_and_no_lerobot():
    code = ("import sys, cofact_piper.piper_cli, cofact_piper.piper_robot, cofact_piper.piper_arm, "
            "cofact_piper.cameras, cofact_piper.safety, cofact_piper.fake_piper; "
            "bad = [m for m in ('torch', 'lerobot', 'transformers') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_emergency_stop_signal_sends_the_sdk_estop(server, channel, recordings, capsys):
    with FakePiper(channel) as fake:
        timer = threading.Timer(2.0, lambda: os.kill(os.getpid(), signal.SIGUSR1))
        timer.start()
        code = piper_cli.run(cli_args(server, channel, recordings, "--max-steps", "600", "--no-home"))
        timer.join()
        time.sleep(0.1)
        assert fake.estopped and fake.disable_count == 0
    assert code == 0 and '"stopped_by": "emergency stop"' in capsys.readouterr().out


def run_client(*args, timeout=240):
    """`cofact-client piper ...` as a user runs it (default log level), in its own process."""
    return subprocess.run([sys.executable, "-m", "cofact_client.cli", "piper", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_fake_arm_and_fake_cameras_dry_run_the_whole_loop_from_the_cli(server, tmp_path):
    done = run_client("--task", "IV", "--port", str(server.port), "--fake-arm", "--fake-cameras", "--max-steps", "80",
                      "--record", str(tmp_path), "--mode", "none")
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["steps"] == 80 and report["chunks"] >= 1 and report["commands_sent"] > 0
    plain = {"mode": "none", "gamma": 0.0, "beta": 0.0}  # sent and applied, whatever the server's defaults
    assert report["cofact"] == plain and report["applied"] == plain
    assert report["waiting_for_first_chunk"] >= 1  # the first tick has no chunk yet: start-up, not staleness
    executed = (tmp_path / "steps.jsonl").read_text().splitlines()  # one line per executed action
    assert (report["waiting_for_first_chunk"] + report["held_for_stale_actions"] + report["held_for_stale_feedback"]
            + len(executed)) == 80


def test_a_missing_can_interface_is_one_line_and_exit_2(tmp_path):
    done = run_client("--task", "IV", "--can", "nocan7", "--fake-cameras", "--wait-s", "1", timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == ("cofact-client piper: PiPer on nocan7: no such CAN interface (see `ip link`; "
                                   "--fake-arm drives a simulated arm instead)")


def test_waiting_for_the_server_is_said_at_the_default_level(tmp_path):
    from cofact_server.serving.launch import free_port

    port = free_port()
    done = run_client("--task", "IV", "--port", str(port), "--fake-arm", "--fake-cameras", "--wait-s", "1.5",
                      timeout=60)
    assert done.returncode == 2
    assert f"waiting for the policy server at ws://127.0.0.1:{port}" in done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("cofact-client piper: cannot reach the policy server")
    grpc_done = run_client("--task", "IV", "--port", str(port), "--transport", "grpc", "--fake-arm", "--fake-cameras",
                           "--wait-s", "1.5", timeout=60)
    assert grpc_done.returncode == 2 and f"waiting for the policy server at 127.0.0.1:{port}" in grpc_done.stderr


def test_stale_actions_are_counted_apart_from_the_wait_for_the_first_chunk(server):
    loop, arm, _, policy = make_loop(server.port, max_steps=60)
    report = loop.run()
    policy.close()
    assert report.waiting_for_first_chunk >= 1 and report.chunks >= 1
    # every tick is accounted for exactly once
    assert (report.commands_sent + report.waiting_for_first_chunk + report.held_for_stale_actions
            + report.held_for_stale_feedback) == report.steps == 60
    assert len(arm.joint_targets) >= report.commands_sent  # plus the holds
    assert report.missed_deadlines == 0  # in fake time no tick is late


def test_an_early_exit_for_the_action_space_closes_the_can_port(server, channel, recordings, capsys):
    from piper_sdk import C_PiperInterface_V2

    with FakePiper(channel):
        code = piper_cli.run(cli_args(server, channel, recordings, "--action-space", "eef"))
    assert code == 2 and "only the joint action space" in capsys.readouterr().err
    sdk = C_PiperInterface_V2(channel, judge_flag=False, can_auto_init=False)  # the SDK's singleton for that name
    assert sdk.GetCanBus().recv_bus is None  # the port the arm opened is shut, though it was never connected


def test_the_piper_flags_are_parsed_once_into_frozen_settings_that_nothing_below_the_commands_sees_as_flags():
    """The two commands (`piper_cli.run`, `trials_cli.run_trials`) and the parser of their flags (`piper_settings`)
    are the only functions of cofact_piper that take the parsed flags; the loop's config, the safety filter, the arm's
    bring-up and the trial runner take the typed, frozen PiperRun / TrialSeries. In cofact_client only the flag layer
    (cli_args, and the builders named *from_args) takes them."""
    import ast
    import dataclasses
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    def flag_takers(folder: Path, flag_layer: str = "") -> set[tuple[str, str]]:
        seen = set()
        for path in folder.rglob("*.py"):
            text = path.read_text()
            if path.name != flag_layer:  # the shared flags' own layer is built for parsers with or without some
                assert not re.search(r"getattr\(args, ", text), path.name  # no probing for a flag
            assert "self.args" not in text, path.name  # nothing keeps the parsed flags
            for fn in (n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)):
                params = fn.args.args + fn.args.kwonlyargs
                if any(a.arg == "args" or (a.annotation is not None and "Namespace" in ast.unparse(a.annotation))
                       for a in params):
                    seen.add((path.name, fn.name))
        return seen

    assert flag_takers(root / "robot_client" / "cofact_piper") == {
        ("piper_cli.py", "run"), ("trials_cli.py", "run_trials"), ("piper_settings.py", "from_args"),
        ("piper_settings.py", "trials_from_args")}
    assert {f for f, name in flag_takers(root / "client" / "cofact_client", "cli_args.py")
            if not name.endswith("from_args")} <= {"cli_args.py"}

    from cofact_client.connection_settings import Connection
    from cofact_piper import piper_settings
    from cofact_piper.trials_cli import add_trials_parser

    p = argparse.ArgumentParser()
    piper_cli.add_arguments(p)
    run = piper_settings.from_args(p.parse_args(["--port", "9", "--fake-arm", "--fake-cameras", "--hz", "20",
                                                 "--mode", "opg", "--rtc", "--no-home", "--record", "out/r"]))
    assert run.connection == Connection(port=9, wait_s=30.0) and run.arm.virtual and run.arm.fake
    assert not run.arm.home and run.cameras.fake and run.record == Path("out/r")
    assert (run.control.hz, run.control.rtc, run.params) == (20.0, True, {"mode": "opg", "gamma": 2.0, "beta": 0.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.control.hz = 5.0
    from cofact_client.metadata import AppliedDefaults

    meta = ServerMetadata("pi05", "tiny", ("top", "wrist"), "state", "prompt", "cofact", 7, 50, 7, (224, 224),
                          AppliedDefaults("none", 0.0, 0.0), ("none", "opg"))
    cfg = piper_cli.loop_config(run.control, meta, "pick", run.params)  # what the loop gets: the typed values
    assert (cfg.hz, cfg.max_steps, cfg.rtc, cfg.cofact) == (20.0, 600, True, run.params)

    sub = argparse.ArgumentParser().add_subparsers()
    trials = piper_settings.trials_from_args(add_trials_parser(sub).parse_args(
        ["--task", "I,IV", "--modes", "none,opg+ccr", "--trials", "3", "--out", "session"]))
    assert (trials.tasks, trials.modes, trials.trials, trials.out) == (("I", "IV"), ("none", "opg+ccr"), 3,
                                                                        Path("session"))
    assert trials.run.control.max_steps == 300  # the trials' own default
    with pytest.raises(dataclasses.FrozenInstanceError):
        trials.seed = 1
