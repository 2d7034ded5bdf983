"""The confounded reaching world: splits, confounder, rendering, dynamics and the scripted expert."""

import numpy as np
import pytest

from cofact_sim import reach_world as rw


@pytest.mark.parametrize("confounder", rw.CONFOUNDERS)
def test_splits_place_the_target_against_or_with_the_dominant_object(confounder):
    cfg = rw.WorldConfig(confounder=confounder)
    rng = np.random.default_rng(0)
    aligned = [rw.sample_scene(cfg, "aligned", rng) for _ in range(50)]
    conflict = [rw.sample_scene(cfg, "conflict", rng) for _ in range(50)]
    train = [rw.sample_scene(cfg, "train", rng) for _ in range(400)]
    assert all(s.target == s.dominant for s in aligned)
    assert all(s.target != s.dominant for s in conflict)
    rate = np.mean([s.target == s.dominant for s in train])
    assert 0.85 < rate < 0.99  # confounder_rate 0.9, plus chance hits of the random 10%


def test_instruction_names_the_target_by_its_unique_colour():
    cfg = rw.WorldConfig()
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = rw.sample_scene(cfg, "conflict", rng)
        named = [o for o in s.objects if o.colour in s.instruction.split()]
        assert named == [s.target_object]
    para = rw.sample_scene(cfg, "paraphrase", rng).instruction
    assert not para.startswith("move to the")


def test_dominant_object_is_visually_dominant():
    rng = np.random.default_rng(2)
    s = rw.sample_scene(rw.WorldConfig(confounder="size", salience=0.8), "aligned", rng)
    others = [o.radius for i, o in enumerate(s.objects) if i != s.dominant]
    assert s.objects[s.dominant].radius > max(others)


def test_render_is_deterministic_and_shows_the_gripper_and_ood_table():
    cfg = rw.WorldConfig(image_size=64)
    s = rw.sample_scene(cfg, "aligned", np.random.default_rng(3))
    a, b = rw.render(s, cfg), rw.render(s, cfg)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    s.gripper = np.array([0.5, 0.02])
    moved = rw.render(s, cfg)
    assert not np.array_equal(a, moved)
    ood = rw.sample_scene(cfg, "ood", np.random.default_rng(3))
    assert len(ood.objects) == cfg.n_objects + 1 and ood.table != rw.TRAIN_TABLE


def test_step_is_bounded_and_ignores_non_finite_actions():
    cfg = rw.WorldConfig()
    s = rw.sample_scene(cfg, "train", np.random.default_rng(4))
    before = s.gripper.copy()
    rw.step(s, np.array([5.0, 5.0]), cfg)
    assert np.linalg.norm(s.gripper - before) <= cfg.max_step + 1e-9
    here = s.gripper.copy()
    rw.step(s, np.array([np.nan, 1.0]), cfg)
    assert np.array_equal(s.gripper, here)


def test_the_expert_succeeds_on_every_split():
    cfg = rw.WorldConfig()
    rng = np.random.default_rng(5)
    for split in ("aligned", "conflict", "ood", "paraphrase"):
        wins = 0
        for _ in range(20):
            s = rw.sample_scene(cfg, split, rng)
            while s.steps < cfg.max_steps:
                for delta in rw.expert_chunk(s, cfg, rng)[:5]:
                    rw.step(s, delta, cfg)
            wins += rw.success(s, cfg)
        assert wins == 20, split


def reach_cmd(server, out, *extra):
    import sys

    return [sys.executable, "-m", "cofact_client.cli", "reach", "--port", str(server.port), "--split", "conflict",
            "--split", "aligned", "--episodes", "2", "--out", str(out), "--wait-s", "30", *extra]


@pytest.mark.slow
def test_reach_cli_runs_closed_loop_through_the_server_and_resumes(server, tmp_path):
    import json
    import subprocess

    out = tmp_path / "reach"
    first = subprocess.run(reach_cmd(server, out, "--workers", "2", "--mode", "opg"), capture_output=True,
                           text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted((r["condition"], r["episode"]) for r in records) == [("aligned", 0), ("aligned", 1),
                                                                         ("conflict", 0), ("conflict", 1)]
    assert all(r["status"] in ("success", "failure") and r["steps"] == 30 and r["mode"] == "opg" for r in records)
    assert all(r["beta"] == 0.0 and r["intervention"] == "opg" for r in records)  # opg pins beta 0, not the server's
    assert all(r["target_is_dominant"] == (r["condition"] == "aligned") for r in records)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["conditions"]) == {"aligned", "conflict"}
    again = subprocess.run(reach_cmd(server, out, "--mode", "opg"), capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "4 already in" in again.stdout
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 4


@pytest.mark.ray
def test_reach_on_ray_writes_the_same_log(server, tmp_path):
    import json
    import subprocess

    out = tmp_path / "reach-ray"
    done = subprocess.run(reach_cmd(server, out, "--ray", "--workers", "2"), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 4 and len({(r["condition"], r["episode"]) for r in records}) == 4


def test_expert_demonstrations_are_a_lerobot_dataset(tmp_path):
    import json

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cofact_lab.reach_dataset import write_reach_dataset

    cfg = rw.WorldConfig(image_size=32, confounder_rate=1.0)
    write_reach_dataset(tmp_path / "ds", 4, cfg, seed=3, progress=False)
    ds = LeRobotDataset("local/cofact_reach", root=tmp_path / "ds", delta_timestamps={"action": [0.0, 0.1, 0.2]})
    assert ds.num_episodes == 4 and ds.num_frames > 4 * 5
    item = ds[0]
    assert tuple(item["observation.image"].shape) == (3, 32, 32) and tuple(item["action"].shape) == (3, 2)
    assert item["task"].startswith("move to the")
    # state/action statistics over all frames (lerobot's per-episode aggregation narrows the quantiles)
    actions = np.stack([ds[i]["action"][0].numpy() for i in range(ds.num_frames)])
    np.testing.assert_allclose(ds.meta.stats["action"]["q99"], np.quantile(actions, 0.99, axis=0), atol=1e-5)
    np.testing.assert_allclose(ds.meta.stats["action"]["min"], actions.min(0), atol=1e-6)
    meta = json.loads((tmp_path / "ds" / "cofact_world.json").read_text())
    assert meta["dominant_named_rate"] == 1.0 and meta["world"]["image_size"] == 32


def test_the_client_takes_the_checkpoints_training_world_and_flags_override_it():
    import argparse

    from cofact_sim.evaluation import add_evaluation_arguments
    from cofact_sim.reach_env import ReachEnvironment, world_for

    p = argparse.ArgumentParser()
    add_evaluation_arguments(p, ReachEnvironment)
    meta = {"trained_on": {"world": {"n_objects": 2, "image_size": 48, "object_radius": [0.08, 0.11],
                                     "confounder": "brightness", "unknown_setting": 1}}}
    world = world_for(meta, p.parse_args([]))
    assert (world.n_objects, world.image_size, world.object_radius, world.confounder) == (2, 48, (0.08, 0.11),
                                                                                          "brightness")
    world = world_for(meta, p.parse_args(["--n-objects", "3", "--colour-and-shape"]))
    assert world.n_objects == 3 and world.colour_only is False and world.image_size == 48
    assert world_for({}, p.parse_args([])) == rw.WorldConfig()  # an untrained checkpoint: the defaults


@pytest.mark.parametrize("confounder", rw.CONFOUNDERS)
def test_slots_layout_and_palette(confounder):
    cfg = rw.WorldConfig(n_objects=2, n_colours=3, layout="slots", confounder=confounder)
    rng = np.random.default_rng(6)
    for split in ("train", "conflict", "ood"):
        for _ in range(30):
            s = rw.sample_scene(cfg, split, rng)
            pos = np.stack([o.position for o in s.objects])
            assert np.abs(pos[:, None] - rw.SLOTS[None]).max(-1).min(1).max() <= 0.031  # each on a slot
            assert len({tuple(np.round(p, 1)) for p in pos}) == len(pos)  # no two on one slot
            if split != "ood":
                assert {o.colour for o in s.objects} <= set(list(rw.COLOURS)[:3])
            if confounder == "place":
                assert np.abs(s.objects[s.dominant].position - rw.SLOTS[0]).max() <= 0.031
    with pytest.raises(ValueError, match="n_objects"):
        rw.WorldConfig(n_objects=4, n_colours=3)


def test_a_world_flag_that_does_not_fit_is_a_clear_error(server, tmp_path):
    import subprocess

    done = subprocess.run(reach_cmd(server, tmp_path / "bad", "--n-objects", "9"), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "n_objects must be in" in done.stderr and "Traceback" not in done.stderr


def test_the_reach_observation_follows_the_servers_typed_metadata():
    from cofact_client.metadata import AppliedDefaults, ServerMetadata
    from cofact_sim.reach_env import ReachEnvironment
    from cofact_sim.simulator import EpisodeSpec

    # key names a guess by "state" in the name would get wrong
    meta = ServerMetadata(policy_type="pi05", checkpoint="x", image_keys=("cam/top", "cam/statecam"),
                          state_key="robot/proprio", prompt_key="instruction", cofact_key="cofact", action_dim=2,
                          chunk_size=10, state_dim=4, image_resolution=(48, 48),
                          defaults=AppliedDefaults("opg", 2.0, 0.15), modes=("none", "opg"))
    env = ReachEnvironment(rw.WorldConfig(), EpisodeSpec("conflict", 0, 3), meta, seed=7)
    obs = env.observation()
    assert set(obs) == {"cam/top", "cam/statecam", "robot/proprio", "instruction"}
    assert obs["cam/top"].shape == (48, 48, 3) and obs["robot/proprio"].shape == (4,)
    np.testing.assert_allclose(obs["robot/proprio"][:2], env.scene.gripper)
    assert obs["instruction"] == env.prompt == env.scene.instruction
    assert env.request_kwargs(5)["seed"] == rw_request_seed(7, "conflict", 3, 5)


def rw_request_seed(*args):
    from cofact_sim.reach_env import request_seed

    return request_seed(*args)
