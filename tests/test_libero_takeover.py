"""The expert taking over from a served policy: its phase read from the scene, the policy driven on loopback as
cofact-client libero drives it, only the expert's frames recorded, and such a recording merged with the expert's own."""

import json

import numpy as np
import pytest

from cofact_lab import libero_dataset as ld
from cofact_lab import libero_expert as ex
from cofact_lab import libero_merge as lm
from cofact_lab import libero_takeover as lt
from cofact_sim import libero_conventions as le
from conftest import start_server, write_libero_recording


def test_the_steps_a_policy_leads_are_seeded_and_in_range():
    draws = [lt.lead_steps(s, (30, 200)) for s in range(200)]
    assert min(draws) >= 30 and max(draws) <= 200 and len(set(draws)) > 50
    assert draws == [lt.lead_steps(s, (30, 200)) for s in range(200)]
    assert lt.lead_steps(3, (60, 60)) == 60
    for bad, named in [("200-100", "no larger than the last"), ("0-5", "from 1 up"), ("many", "a range of steps")]:
        with pytest.raises(ValueError, match=named):
            lt.parse_after(bad)


def test_bad_takeover_flags_are_refused_in_one_line(tmp_path):
    from conftest import launch

    for flags, named in [(["--takeover-port", "1", "--takeover-after", "200-100"], "--takeover-after '200-100'"),
                         (["--takeover-port", str(launch.free_port())], "no cofact-serve answers")]:
        with pytest.raises(SystemExit) as exc:
            ld.main(["--out", str(tmp_path / "rec"), *flags])
        assert named in str(exc.value) and "\n" not in str(exc.value)
    assert not (tmp_path / "rec").exists()


def test_the_summary_counts_episodes_the_policy_finished_apart_from_the_expert(tmp_path):
    rows = [{"task_id": 0, "episode": 20, "success": True, "frames": 90, "lead_steps": 40},
            {"task_id": 0, "episode": 21, "success": False, "frames": 0, "lead_steps": 130, "lead_success": True},
            {"task_id": 1, "episode": 20, "success": False, "frames": 280, "lead_steps": 55}]
    (tmp_path / "attempts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = ld.summary(tmp_path)
    assert out["per_task"][0] == {"success": 1, "n": 1, "wilson95": out["per_task"][0]["wilson95"],
                                  "policy_finished": 1}
    assert out["per_task"][1]["n"] == 1 and out["per_task"][1]["policy_finished"] == 0
    assert (out["episodes"], out["frames"]) == (1, 90)


def test_a_takeover_recording_merges_with_the_experts_own_and_the_merge_names_both(tmp_path):
    own = write_libero_recording(tmp_path / "own", [(0, 20, 4)], size=16, seed=0).parent
    settings = {**json.loads((own / "cofact_libero.json").read_text()), "seed": 10,
                "takeover": {"checkpoint": "runs/libero/some_save", "after": [30, 200]}}
    led = write_libero_recording(tmp_path / "led", [(0, 20, 3)], size=16, seed=1, settings=settings).parent
    out = lm.merge(tmp_path / "both", [own, led])
    assert (out["episodes"], out["frames"]) == (2, 7)
    merged = json.loads((tmp_path / "both" / "cofact_libero.json").read_text())
    assert merged["seed"] == [7, 10] and merged["takeover"] == [None, settings["takeover"]]
    noisier = write_libero_recording(tmp_path / "noisier", [(0, 21, 3)], size=16,
                                     settings={**settings, "noise": 0.3}).parent
    with pytest.raises(ValueError, match="other settings than .*: noise"):
        lm.merge(tmp_path / "no", [own, noisier])


@pytest.fixture(scope="module")
def soup_scene():
    le.seed_globally()
    task = le.load_suite("object")[0]  # prepares LIBERO (headless, its patches) before its scenes are imported
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(bddl_file_name=str(task.bddl_file), camera_heights=64, camera_widths=64)
    env.seed(le.DEFAULT_SEED)
    yield env, task
    env.close()


@pytest.mark.libero
@pytest.mark.timeout(900)
def test_the_expert_reads_from_the_scene_whether_the_object_is_in_its_hand(soup_scene):
    env, task = soup_scene
    obs = ex.reset_episode(env, task, 0)
    expert = ex.PickPlaceExpert(env)
    rest = ex.object_extent(env, expert.obj).lo[2]
    assert ex.PickPlaceExpert(env).take_over(obs, rest) == "release"  # the can on the table: pick it afresh
    for _ in range(le.MAX_STEPS["object"]):
        obs, _, _, _ = env.step(expert.act(obs).tolist())
        if expert.phase == "carry" and expert.timer > 5:
            break
    assert expert.phase == "carry"
    fresh = ex.PickPlaceExpert(env)
    assert fresh.take_over(obs, rest) == "carry" and fresh.history == ["takeover", "carry"]
    assert fresh.grip_offset == pytest.approx(expert.grip_offset, abs=0.02)


@pytest.mark.libero
@pytest.mark.timeout(1800)
def test_the_expert_takes_over_a_served_policy_and_records_only_its_own_frames(tmp_path, soup_scene):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    env, task = soup_scene
    server = start_server(tmp_path, "--ckpt", "libero-object", "--grpc-port", "-1")
    try:
        policy, checkpoint = lt.connect("127.0.0.1", server.port)
        assert checkpoint.endswith("libero-object")
        # the lead is the client's loop: 5 actions a chunk, seeded requests, so the same lead lands the same
        ends = []
        for _ in range(2):
            obs = ex.reset_episode(env, task, 0)
            obs, steps, done = lt.PolicyLead(policy, task, 0, seed=7, steps=12)(env, obs)
            ends.append(np.asarray(obs["robot0_eef_pos"]))
            assert (steps, done) == (12, False)
        np.testing.assert_allclose(ends[0], ends[1], atol=1e-6)
        start = np.asarray(ex.reset_episode(env, task, 0)["robot0_eef_pos"])
        assert np.linalg.norm(ends[0] - start) > 0.005  # the policy moved the hand

        out = tmp_path / "rec"
        ld.main(["--out", str(out), "--tasks", "1", "--init-states", "3", "--size", "32", "--seed", "10",
                 "--takeover-port", str(server.port), "--takeover-after", "20-20"])
    finally:
        server.stop()
    (attempt,) = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
    assert attempt["lead_steps"] == 20 and attempt["phases"][0] == "takeover" and not attempt["lead_success"]
    settings = json.loads((out / "cofact_libero.json").read_text())
    assert settings["takeover"] == {"checkpoint": checkpoint, "after": [20, 20]}
    assert attempt["frames"] == attempt["steps"]  # the expert's steps: the policy's 20 are not recorded
    if attempt["success"]:
        assert LeRobotDataset(ld.REPO_ID, root=out / "lerobot").num_frames == attempt["frames"]
