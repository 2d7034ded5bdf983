"""LIBERO client: openpi's conventions, perturbations, and the real CLI end to end against the real server."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from openpi_client import image_tools as openpi_image_tools

from cofact_sim import libero_conventions as le
from cofact_sim.perturbations import (
    CATEGORIES,
    PerturbationSpec,
    apply_to_image,
    apply_to_prompt,
    apply_to_scene,
    episode_rng,
)

pytestmark = pytest.mark.libero


# ------------------------------------------------------------------ conventions (openpi examples/libero)
def test_suite_constants_follow_openpi():
    assert le.MAX_STEPS == {"spatial": 220, "object": 280, "goal": 300, "10": 520, "90": 400}
    assert le.NUM_WAIT_STEPS == 10 and le.WAIT_ACTION == [0, 0, 0, 0, 0, 0, -1]
    assert (le.RENDER_SIZE, le.MODEL_IMAGE_SIZE, le.DEFAULT_SEED) == (256, 224, 7)
    import argparse

    from cofact_sim.libero_environment import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args([])
    assert (args.replan_steps, args.seed, args.episodes, args.suite) == (5, 7, 50, "goal")
    assert "(default: 7)" in p.format_help()  # --help shows the defaults


def test_images_are_rotated_180_and_resized_with_pad_like_openpi():
    rng = np.random.default_rng(0)
    agent = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (256, 200, 3), dtype=np.uint8)  # non-square: padding matters
    a, w = le.camera_images({"agentview_image": agent, "robot0_eye_in_hand_image": wrist})
    ref_a = openpi_image_tools.resize_with_pad(np.ascontiguousarray(agent[::-1, ::-1]), 224, 224)
    ref_w = openpi_image_tools.resize_with_pad(np.ascontiguousarray(wrist[::-1, ::-1]), 224, 224)
    np.testing.assert_array_equal(a, ref_a)
    np.testing.assert_array_equal(w, ref_w)
    assert a.shape == (224, 224, 3) and a.dtype == np.uint8


def test_state_is_eef_pos_axis_angle_and_gripper():
    half = np.sqrt(0.5)
    obs = {"robot0_eef_pos": np.array([0.1, 0.2, 0.3]), "robot0_eef_quat": np.array([half, 0, 0, half]),
           "robot0_gripper_qpos": np.array([0.04, -0.04])}
    state = le.robot_state(obs)
    assert state.shape == (8,) and state.dtype == np.float32
    np.testing.assert_allclose(state, [0.1, 0.2, 0.3, np.pi / 2, 0, 0, 0.04, -0.04], atol=1e-6)
    np.testing.assert_allclose(le.quat_to_axis_angle(np.array([0, 0, 0, 1.0])), 0.0)


# ------------------------------------------------------------------ perturbations
@pytest.fixture(scope="module")
def goal_env():
    task = le.load_suite("goal")[0]
    env = le.make_env(task)
    yield env, task
    env.close()


def scene_state(env):
    m, d = env.env.sim.model, env.env.sim.data
    return {name: np.array(getattr(m, name)).copy() for name in
            ("cam_pos", "cam_quat", "cam_fovy", "light_diffuse", "light_dir", "mat_texid", "mat_rgba")} | \
        {"qpos": np.array(d.qpos).copy()}


SCENE_FIELDS = {"camera": {"cam_pos", "cam_quat", "cam_fovy"}, "light": {"light_diffuse", "light_dir"},
                "background": {"mat_texid", "mat_rgba"}, "robot": {"qpos"}, "layout": {"qpos"}}


@pytest.mark.parametrize("category", sorted(SCENE_FIELDS))
def test_scene_perturbation_changes_only_its_part_deterministically(goal_env, category):
    env, task = goal_env
    spec = PerturbationSpec(category, 1.0)

    def perturbed(seed):
        env.reset()
        env.set_init_state(task.init_states[0])
        before = scene_state(env)
        apply_to_scene(env, spec, episode_rng(seed, 0, 0, spec))
        return before, scene_state(env)

    before, after = perturbed(7)
    changed = {k for k in before if not np.array_equal(before[k], after[k])}
    assert changed and changed <= SCENE_FIELDS[category]
    if category in ("robot", "layout"):
        moved = np.nonzero(~np.isclose(before["qpos"], after["qpos"]))[0]
        robot_idx = set(np.asarray(env.env.robots[0]._ref_joint_pos_indexes).tolist())
        assert (set(moved.tolist()) <= robot_idx) == (category == "robot")
    _, again = perturbed(7)
    assert all(np.array_equal(after[k], again[k]) for k in after)  # same seed, same scene
    _, other = perturbed(8)
    assert any(not np.array_equal(after[k], other[k]) for k in SCENE_FIELDS[category])


def test_noise_changes_pixels_deterministically_and_only_for_noise():
    img = np.full((224, 224, 3), 128, np.uint8)
    spec = PerturbationSpec("noise", 0.5)
    a = apply_to_image(img, spec, episode_rng(7, 0, 0, spec))
    b = apply_to_image(img, spec, episode_rng(7, 0, 0, spec))
    assert a.shape == img.shape and np.abs(a.astype(int) - 128).mean() > 1
    np.testing.assert_array_equal(a, b)
    light = PerturbationSpec("light", 1.0)
    assert apply_to_image(img, light, episode_rng(7, 0, 0, light)) is img


def test_language_paraphrases_deterministically_and_only_for_language():
    text = "put the bowl on the plate"
    spec = PerturbationSpec("language", 1.0)
    outs = {apply_to_prompt(text, spec, episode_rng(7, 0, e, spec)) for e in range(8)}
    assert text not in outs and len(outs) > 1
    again = [apply_to_prompt(text, spec, episode_rng(7, 0, 3, spec)) for _ in range(2)]
    assert again[0] == again[1]
    cam = PerturbationSpec("camera", 1.0)
    assert apply_to_prompt(text, cam, episode_rng(7, 0, 0, cam)) == text


def test_perturb_spec_parsing():
    assert [s.category for s in PerturbationSpec.parse("all")] == list(CATEGORIES)
    assert PerturbationSpec.parse("light:0.5") == [PerturbationSpec("light", 0.5)]
    with pytest.raises(ValueError, match="unknown category"):
        PerturbationSpec.parse("wind")
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        PerturbationSpec.parse("camera:3")


# ------------------------------------------------------------------ the CLI end to end
def libero_cmd(server, out, *extra):
    return [sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "goal", "--tasks", "0",
            "--port", str(server.port), "--out", str(out), "--max-steps", "15", "--wait-s", "30", *extra]


def test_cli_runs_an_episode_and_writes_log_summary_plot_video(server, tmp_path):
    out = tmp_path / "run"
    done = subprocess.run(libero_cmd(server, out, "--episodes", "1", "--video-dir", str(tmp_path / "videos"),
                                     "--mode", "cfg", "--gamma", "1.5", "--beta", "0.1", "--api-key", "s3cret"),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for key in ("task", "episode", "success", "steps", "wall_s", "mode", "gamma", "beta", "perturbation", "seed",
                "status", "prompt", "policy_s", "render_s"):
        assert key in record
    assert record["status"] in ("success", "failure") and record["steps"] == 15
    assert record["prompt"] == "open the middle drawer of the cabinet"  # the env's own instruction
    # what the server applied (its replies' "cofact" map), beside what was asked
    assert (record["mode"], record["gamma"], record["beta"], record["seed"]) == ("cfg", 1.5, 0.1, 7)
    assert record["requested"] == {"mode": "cfg", "gamma": 1.5, "beta": 0.1}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["conditions"]["none"]["episodes"] == 1
    assert summary["parameters"] == "cfg+ccr (gamma 1.5, beta 0.1): mode cfg, gamma 1.5, beta 0.1" and \
        summary["checkpoint"]
    assert record["intervention"] == "cfg+ccr (gamma 1.5, beta 0.1)"  # what was applied, named
    assert (out / "success_per_task.png").stat().st_size > 1000
    assert (tmp_path / "videos" / "goal_task00_ep000_none.mp4").stat().st_size > 1000
    assert "all" in done.stdout and "95% CI" in done.stdout
    assert "step 10/15" in done.stderr  # progress within the episode, not only per episode
    run_json = (out / "run.json").read_text()
    assert "s3cret" not in run_json and json.loads(run_json)["config"]["mode"] == "cfg"


def test_an_episode_reruns_the_same_because_each_request_carries_its_noise_seed(server, tmp_path):
    from cofact_sim.libero_environment import request_seed

    figures = []
    for run, workers in (("a", "1"), ("b", "1"), ("c", "2")):
        done = subprocess.run(libero_cmd(server, tmp_path / run, "--episodes", "2", "--workers", workers,
                                         "--mode", "none"), capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        records = [json.loads(x) for x in (tmp_path / run / "episodes.jsonl").read_text().splitlines()]
        figures.append({r["episode"]: (r["step_mean"], r["jerk_mean"], r["seam_mean"]) for r in records})
    # the same actions, step by step: one episode at a time, exactly
    assert figures[0] == figures[1] and figures[0][0] != figures[0][1]
    # two at once share the server's batches, whose sums round differently: the same noise, to rounding
    for episode in (0, 1):
        assert figures[2][episode] == pytest.approx(figures[0][episode], rel=1e-3)
    assert request_seed(7, 0, 1, 5) == request_seed(7, 0, 1, 5)
    assert len({request_seed(7, t, e, s) for t in (0, 1) for e in (0, 1) for s in (0, 5)}) == 8


def test_rerun_resumes_after_a_kill_without_repeating_or_losing(server, tmp_path):
    out = tmp_path / "resume"
    log = out / "episodes.jsonl"
    proc = subprocess.Popen(libero_cmd(server, out, "--episodes", "2"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not (log.exists() and log.read_text().count("\n") >= 1):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["episode"] for r in first] == [0]
    done = subprocess.run(libero_cmd(server, out, "--episodes", "2"), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "1 already in" in done.stdout
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(r["episode"] for r in records) == [0, 1]
    # no --mode: the records say what the server applied, its defaults, not null
    defaults = server_defaults(server)
    assert all((r["mode"], r["gamma"], r["beta"]) == (defaults["mode"], defaults["gamma"], defaults["beta"])
               for r in records)
    # the same --out with other settings is refused, naming them, before any episode runs
    other = subprocess.run(libero_cmd(server, out, "--episodes", "2", "--mode", "none"), capture_output=True,
                           text=True, timeout=120)
    assert other.returncode == 2 and f"mode={defaults['mode']!r} (now 'none')" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1 and len(log.read_text().splitlines()) == 2


def server_defaults(server) -> dict:
    from cofact_client import connect

    policy = connect("127.0.0.1", server.port, "ws")
    try:
        return policy.metadata["defaults"]
    finally:
        policy.close()


def test_unreachable_server_is_a_clear_error(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--port", str(port), "--wait-s", "1",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "cannot reach the policy server" in done.stderr


def test_episode_whose_server_call_fails_is_recorded_as_an_error(tmp_path, launch_server, server):
    srv = launch_server(tmp_path)
    out = tmp_path / "err"
    log = out / "episodes.jsonl"
    proc = subprocess.Popen(libero_cmd(srv, out, "--episodes", "2", "--wait-s", "3"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not (log.exists() and log.read_text().count("\n") >= 1):
        time.sleep(0.2)
    srv.stop(signal.SIGKILL)  # the server is gone for the second episode
    output, _ = proc.communicate(timeout=240)
    # a run with an errored episode exits 1 and says how many
    assert proc.returncode == 1 and "1 of 2 episodes ended in an error" in output, output[-2000:]
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["status"] for r in records][0] in ("success", "failure")
    assert records[1]["status"] == "error" and "ServerUnavailable" in records[1]["error"]
    summary = json.loads((out / "summary.json").read_text())["conditions"]["none"]
    # as openpi counts it: the error is a failure in the rate, and listed apart
    assert summary["errors"] == 1 and summary["episodes"] == 2
    assert summary["success_rate"] == summary["successes"] / 2
    # another server of the same checkpoint: --retry-errors runs the errored episode again, the first stays
    done = subprocess.run(libero_cmd(server, out, "--episodes", "2", "--retry-errors"), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "1 already in" in done.stdout
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(records) == 3 and records[2]["episode"] == 1 and records[2]["status"] in ("success", "failure")
    assert json.loads((out / "summary.json").read_text())["conditions"]["none"]["errors"] == 0


def test_a_mode_the_server_lacks_is_refused_before_any_episode(server, tmp_path):
    done = subprocess.run(libero_cmd(server, tmp_path / "bad", "--episodes", "1", "--mode", "opgg"),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--mode 'opgg' is not a mode this server has" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad" / "episodes.jsonl").exists()


def test_a_run_whose_every_episode_errors_exits_non_zero(tmp_path, launch_server):
    srv = launch_server(tmp_path, "--max-message-mb", "0.1")  # a LIBERO observation is about 0.3 MB
    try:
        done = subprocess.run(libero_cmd(srv, tmp_path / "errs", "--episodes", "1", "--max-steps", "2"),
                              capture_output=True, text=True, timeout=300)
    finally:
        srv.stop()
    assert done.returncode == 1, done.stderr[-2000:]
    assert "every episode failed to run" in done.stderr
    (record,) = [json.loads(line) for line in (tmp_path / "errs" / "episodes.jsonl").read_text().splitlines()]
    assert record["status"] == "error"


def test_glfw_on_a_headless_machine_is_one_line(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")} | {"MUJOCO_GL": "glfw"}
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--out", str(tmp_path), "--port", "9",
                           "--wait-s", "1"], capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 2 and "MUJOCO_GL=glfw needs a display" in done.stderr and "MUJOCO_GL=egl" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_openpi_suite_names_are_aliases_and_an_unknown_suite_is_one_line(tmp_path):
    assert le.resolve_suite("libero_goal") == le.resolve_suite("goal") == ("goal", None)
    assert le.resolve_suite("libero_10") == ("10", None)
    assert le.resolve_suite("libero_object_swap") == ("object", "swap")
    with pytest.raises(le.UnknownSuite, match="libero_spatial"):
        le.resolve_suite("libero_nope")
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "libero_nope", "--out",
                           str(tmp_path), "--port", "9", "--wait-s", "1"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "unknown LIBERO suite 'libero_nope'" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "libero_goal", "--tasks",
                           "3-12", "--out", str(tmp_path), "--port", "9", "--wait-s", "1"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "task ids [10, 11, 12] do not exist" in done.stderr


def libero_run(server, *argv):
    """The evaluation the flags describe, the server's metadata and the run's setup, as the driver makes them."""
    import argparse

    from cofact_client import connect
    from cofact_client.metadata import ServerMetadata
    from cofact_sim import evaluation_settings
    from cofact_sim.libero_environment import LiberoEnvironment, add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    evaluation = evaluation_settings.from_args(p.parse_args(["--port", str(server.port), "--wait-s", "5", *argv]),
                                               LiberoEnvironment.Options)
    policy = connect("127.0.0.1", server.port, "ws")
    try:
        meta = ServerMetadata.from_wire(policy.metadata)
    finally:
        policy.close()
    return evaluation, meta, LiberoEnvironment.prepare(evaluation, meta)


def test_each_worker_seeds_numpy_globally_as_openpi_does(server):
    from cofact_sim.evaluation import EpisodeWorker
    from cofact_sim.libero_environment import LiberoEnvironment

    evaluation, meta, setup = libero_run(server, "--seed", "7")
    np.random.seed(12345)
    worker = EpisodeWorker(LiberoEnvironment, setup, evaluation, meta)
    try:
        after = np.random.random(4)
    finally:
        worker.close()
    np.random.seed(7)
    np.testing.assert_array_equal(after, np.random.random(4))


def test_a_server_gone_before_the_worker_processes_connect_makes_error_records(server):
    """Two spawned workers, the server gone after the start-up check: each episode is an error record that
    names the cause; no traceback, no broken pool."""
    import dataclasses
    import socket

    from cofact_sim.evaluation import run_jobs
    from cofact_sim.libero_environment import LiberoEnvironment

    evaluation, meta, setup = libero_run(server, "--tasks", "0", "--episodes", "2", "--workers", "2", "--wait-s", "0.5")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        gone = dataclasses.replace(evaluation.connection, port=s.getsockname()[1])  # nothing listens there any more
    evaluation = dataclasses.replace(evaluation, connection=gone)
    records: list[dict] = []
    run_jobs(LiberoEnvironment, setup, LiberoEnvironment.episodes(evaluation, setup), evaluation, meta, records.append)
    assert sorted(r["episode"] for r in records) == [0, 1]
    assert all(r["status"] == "error" and "ServerUnavailable" in r["error"] for r in records)
    assert all(r["task"] == "open the middle drawer of the cabinet" and r["suite"] == "goal" for r in records)
