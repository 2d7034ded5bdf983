"""The paper's PiPer experiment end to end at tiny scale, with the README's commands: lerobot-record on the
virtual CAN bus (fake follower, fake leader arm, fake cameras) writes a LeRobotDataset v3 with two video
streams; lerobot-replay drives the fake arm through the safety layer; lerobot-train fine-tunes a tiny
cofact_pi05 on it; cofact-serve loads the result; `cofact-client piper trials` scores two trials."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.train]
REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CAMERAS = ("{top: {type: cofact_fake, width: 64, height: 48, fps: 10}, "
           "wrist: {type: cofact_fake, width: 64, height: 48, fps: 10, view: wrist}}")
ONE_CAMERA = "{top: {type: cofact_fake, width: 64, height: 48, fps: 10}}"
WIRE_KEYS = json.dumps({"observation/image": "observation.images.top",
                        "observation/wrist_image": "observation.images.wrist", "observation/state": "observation.state"})


def run(*cmd, stdin=None, timeout=300):
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, input=stdin, timeout=timeout)
    assert done.returncode == 0, f"{cmd[0]} exit {done.returncode}:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    return done


def test_record_replay_train_serve_and_score_trials(tmp_path, launch_server):
    probe = subprocess.run([sys.executable, "-c", "import pyrealsense2"], capture_output=True, text=True)
    if probe.returncode:  # lerobot-record imports it for its RealSense camera config, whatever the cameras
        pytest.skip(f"lerobot-record needs pyrealsense2, which does not load: {probe.stderr.strip().splitlines()[-1]}")
    data = tmp_path / "piper_iv"
    run(BIN / "lerobot-record", "--robot.type=cofact_piper", "--robot.can_name=follower0", "--robot.fake_arm=true",
        f"--robot.cameras={CAMERAS}", "--teleop.type=cofact_piper_leader", "--teleop.can_name=leader0",
        "--teleop.fake=demo", "--teleop.fake_seconds=1.5", "--dataset.repo_id=local/piper_iv", f"--dataset.root={data}",
        "--dataset.single_task=pick the red cube into the yellow plate", "--dataset.num_episodes=2",
        "--dataset.fps=10", "--dataset.episode_time_s=1.5", "--dataset.reset_time_s=0.5",
        "--dataset.push_to_hub=false", "--display_data=false", "--play_sounds=false")
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and info["robot_type"] == "cofact_piper"
    assert {k for k, v in info["features"].items() if v["dtype"] == "video"} == {"observation.images.top",
                                                                                "observation.images.wrist"}
    assert info["features"]["action"]["shape"] == [7] and len(list((data / "videos").rglob("*.mp4"))) == 2
    # resuming that recording with one camera fewer: one line naming the feature, exit 2, the recording untouched
    other = subprocess.run([BIN / "lerobot-record", "--robot.type=cofact_piper", "--robot.can_name=follower1",
                            "--robot.fake_arm=true", f"--robot.cameras={ONE_CAMERA}",
                            "--teleop.type=cofact_piper_leader", "--teleop.can_name=leader1", "--teleop.fake=demo",
                            "--teleop.fake_seconds=1", "--dataset.repo_id=local/piper_iv", f"--dataset.root={data}",
                            "--dataset.single_task=pick", "--dataset.num_episodes=1", "--dataset.fps=10",
                            "--dataset.push_to_hub=false", "--display_data=false", "--play_sounds=false",
                            "--resume=true"], capture_output=True, text=True, timeout=300)
    refusal = [line for line in other.stderr.splitlines() if line.startswith("lerobot-record: ")]
    # the last line, with no traceback of the refusal (lerobot's own import-time notes may come before it)
    assert other.returncode == 2 and other.stderr.strip().splitlines()[-1] == refusal[-1], other.stderr[-3000:]
    assert "ValueError" not in other.stderr
    assert refusal == ["lerobot-record: the dataset was recorded with other features: the dataset has "
                       "observation.images.wrist that this robot does not (record into another --dataset.root, or "
                       "with the same cameras)"], other.stderr[-3000:]
    assert json.loads((data / "meta" / "info.json").read_text())["total_episodes"] == 2

    replay = run(BIN / "lerobot-replay", "--robot.type=cofact_piper", "--robot.can_name=replay0",
                 "--robot.fake_arm=true", "--dataset.repo_id=local/piper_iv", f"--dataset.root={data}",
                 "--dataset.episode=0", "--dataset.fps=10", "--play_sounds=false")
    assert "disconnected (holding;" in replay.stderr + replay.stdout

    train = tmp_path / "train"
    run(BIN / "lerobot-train", "--dataset.repo_id=local/piper_iv", f"--dataset.root={data}",
        "--dataset.video_backend=pyav", "--policy.type=cofact_pi05",
        f"--policy.model_dimensions={(REPO / 'docs' / 'piper' / 'tiny_dimensions.json').read_text().strip()}",
        "--policy.image_resolution=[64,64]", "--policy.chunk_size=10", "--policy.n_action_steps=10",
        "--policy.max_action_dim=7", "--policy.max_state_dim=7", "--policy.tokenizer_max_length=32",
        f"--policy.wire_keys={WIRE_KEYS}", "--policy.optimizer_betas=[0.9,0.95]", "--policy.scheduler_warmup_steps=1",
        "--policy.scheduler_decay_steps=2", "--steps=2", "--batch_size=2", "--save_freq=2", "--log_freq=1",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
        f"--output_dir={train}")
    server = launch_server(tmp_path, "--ckpt", train / "checkpoints" / "last" / "pretrained_model")
    try:
        out = tmp_path / "trials"
        run(BIN / "cofact-client", "piper", "trials", "--task", "IV", "--trials", "1", "--modes", "none,opg+ccr",
            "--port", server.port, "--fake-arm", "--fake-cameras", "--max-steps", "30", "--hz", "5",
            "--action-deadline-s", "10", "--out", out,
            stdin="\ny\n\nn\n")
    finally:
        server.stop()
    summary = json.loads((out / "report.json").read_text())
    assert summary["trials_done"] == 2 and [c["successes"] for c in summary["cells"]] in ([1, 0], [0, 1])
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert all(r["steps"] == 30 and r["status"] == "done" for r in records)
    assert sum(r["policy_commands"] for r in records) > 0  # the fine-tuned model drove the fake arm
    assert (out / "report.png").stat().st_size > 10_000
    assert all((out / v).stat().st_size > 0 for r in records for v in r["videos"])
