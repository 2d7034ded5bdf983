"""The scripted LIBERO-object expert and its demonstrations, in real LIBERO scenes (robosuite, headless)."""

import json

import numpy as np
import pytest

from cofact_lab import libero_dataset as ld
from cofact_lab import libero_expert as ex
from cofact_sim import libero_conventions as le

pytestmark = pytest.mark.libero


@pytest.fixture(scope="module")
def object_tasks():
    le.seed_globally()
    return le.load_suite("object")


@pytest.fixture(scope="module")
def soup_scene(object_tasks):
    """Task 0 (the alphabet soup), from the benchmark's initial state 0, after the wait steps; its cameras at 64 px
    (the expert reads no image, and rendering is most of a step's cost here)."""
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(bddl_file_name=str(object_tasks[0].bddl_file), camera_heights=64, camera_widths=64)
    env.seed(le.DEFAULT_SEED)
    obs = ex.reset_episode(env, object_tasks[0], 0)
    yield env, obs
    env.close()


def test_the_task_names_the_object_to_pick_and_the_basket(soup_scene):
    env, _ = soup_scene
    assert ex.task_objects(env) == ("alphabet_soup_1", "basket_1")


def test_object_extent_comes_from_the_geoms_not_the_reported_position(soup_scene):
    env, obs = soup_scene
    can = ex.object_extent(env, "alphabet_soup_1")
    pos = obs["alphabet_soup_1_pos"]
    assert np.all(can.lo[:2] < pos[:2]) and np.all(pos[:2] < can.hi[:2])
    assert 0.05 < can.size[2] < 0.12  # a soup can, standing
    assert abs(can.lo[2] - ex.object_extent(env, "cream_cheese_1").lo[2]) < 0.01  # both stand on the table
    assert ex.object_extent(env, "basket_1").size[0] > 0.1


def test_episodes_past_the_benchmark_are_seeded_placements_none_of_its_states(soup_scene, object_tasks):
    env, _ = soup_scene
    task = object_tasks[0]

    def placement(episode, seed):
        np.random.seed(seed)
        obs = ex.reset_episode(env, task, episode)
        return np.concatenate([obs["alphabet_soup_1_pos"], obs["basket_1_pos"]])

    first, again, other = placement(50, 1), placement(50, 1), placement(51, 2)
    np.testing.assert_allclose(first, again, atol=1e-6)  # the caller's seed decides the placement
    assert np.abs(first - other).max() > 0.01
    benchmark = [placement(e, 0) for e in range(3)]
    assert min(np.abs(first - b).max() for b in benchmark) > 0.01
    np.testing.assert_allclose(benchmark[0], placement(0, 7), atol=1e-6)  # a benchmark state ignores the seed


class _MissFirst(ex.PickPlaceExpert):
    """Closes its first grasp 8 cm above the object (an empty grasp), as a real miss would."""

    def act(self, obs):
        saved = ex.GRASP_DEPTH
        if self.attempts == 1:
            ex.GRASP_DEPTH = saved - 0.08
        try:
            return super().act(obs)
        finally:
            ex.GRASP_DEPTH = saved


@pytest.mark.timeout(1200)  # one expert episode: about a minute unloaded, many on a loaded machine
def test_a_missed_grasp_is_noticed_and_retried_and_the_can_lands_in_the_basket(soup_scene, object_tasks,
                                                                                monkeypatch):
    env, _ = soup_scene
    monkeypatch.setattr(ex, "PickPlaceExpert", _MissFirst)
    r = ex.run_episode(env, object_tasks[0], 0)
    assert r.attempts == 2 and r.phases.count("release") == 1
    assert r.success and r.steps < le.MAX_STEPS["object"]
    assert env.env._check_success()  # noqa: SLF001  (the task's own predicate)


def test_the_dataset_image_is_what_the_server_feeds_the_model():
    import torch

    from cofact_server.model.engine.preparation import model_pixels

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    ours = ld.model_view(image, 96)
    server = ((model_pixels([image], (96, 96), torch.device("cpu"))[0] + 1) / 2).permute(1, 2, 0).numpy()
    assert ours.shape == (96, 96, 3) and ours.dtype == np.uint8
    assert np.abs(ours / 255.0 - server).max() <= 0.5 / 255 + 1e-6


def test_noisy_execution_is_seeded_and_keeps_the_gripper():
    a = np.array([0.5, -0.2, 0.1, 0, 0, 0, 1.0])
    x, y = ld.NoisyExecution(0.3, 5)(a), ld.NoisyExecution(0.3, 5)(a)
    np.testing.assert_array_equal(x, y)
    assert x[6] == 1.0 and np.all(x[3:6] == 0) and not np.allclose(x[:3], a[:3])
    assert np.all(np.abs(x) <= 1)
    np.testing.assert_array_equal(ld.NoisyExecution(0.0, 5)(a), a)


@pytest.mark.timeout(1800)  # two expert episodes with both cameras at 256 px, as the client renders them
def test_recording_keeps_successes_in_openpi_conventions_and_resumes(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "rec"
    ld.main(["--out", str(out), "--tasks", "1", "--init-states", "3", "--size", "64"])
    attempts = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
    assert [(a["task_id"], a["episode"], a["success"]) for a in attempts] == [(1, 3, True)]
    assert attempts[0]["pushes"] == 0 and attempts[0]["push_frames"] == []  # no --pushes, none logged
    ds = LeRobotDataset(ld.REPO_ID, root=out / "lerobot")
    assert ds.num_episodes == 1 and ds.num_frames == attempts[0]["frames"] == attempts[0]["steps"]
    item = ds[0]
    assert item[ld.IMAGE_KEY].shape == (3, 64, 64) and item[ld.WRIST_KEY].shape == (3, 64, 64)
    assert item["observation.state"].shape == (8,) and item["action"].shape == (7,)
    assert item["task"] == "pick up the cream cheese and place it in the basket"
    stats = json.loads((out / "lerobot" / "meta" / "stats.json").read_text())
    assert stats["action"]["min"][6] == -1.0 and stats["action"]["max"][6] == 1.0  # open and close both seen

    # the same command again: nothing to do, nothing added
    ld.main(["--out", str(out), "--tasks", "1", "--init-states", "3", "--size", "64"])
    assert len((out / "attempts.jsonl").read_text().splitlines()) == 1
    # a longer list of initial states: only the new one runs, appended to the same dataset
    ld.main(["--out", str(out), "--tasks", "1", "--init-states", "3-4", "--size", "64"])
    attempts = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
    assert [(a["task_id"], a["episode"]) for a in attempts] == [(1, 3), (1, 4)]
    ds = LeRobotDataset(ld.REPO_ID, root=out / "lerobot")
    assert ds.num_episodes == sum(a["success"] for a in attempts)
    assert ds.num_frames == sum(a["frames"] for a in attempts if a["success"])
    # other settings into the same recording: one line, naming what differs
    with pytest.raises(SystemExit) as exc:
        ld.main(["--out", str(out), "--tasks", "1", "--init-states", "3", "--size", "96"])
    assert "size" in str(exc.value) and "\n" not in str(exc.value)
    capsys.readouterr()


@pytest.mark.timeout(1800)  # two expert episodes, one in each of two processes
def test_a_recording_in_two_processes_is_merged_into_one_dataset_and_resumes(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "rec"
    argv = ["--out", str(out), "--tasks", "0,1", "--init-states", "3", "--size", "64", "--workers", "2"]
    ld.main(argv)
    shards = [[json.loads(x) for x in (sh / "attempts.jsonl").read_text().splitlines()] for sh in ld.shard_roots(out)]
    # one episode dealt to each process, each into its own shard
    assert sorted((a["task_id"], a["episode"]) for sh in shards for a in sh) == [(0, 3), (1, 3)]
    assert [len(sh) for sh in shards] == [1, 1]
    attempts = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
    kept = [a for a in attempts if a["success"]]
    assert kept, "the expert succeeds on these two placements"
    ds = LeRobotDataset(ld.REPO_ID, root=out / "lerobot")
    assert ds.num_episodes == len(kept) and ds.num_frames == sum(a["frames"] for a in kept)
    names = {0: "pick up the alphabet soup and place it in the basket",
             1: "pick up the cream cheese and place it in the basket"}
    assert {ds[i]["task"] for i in range(ds.num_frames)} == {names[a["task_id"]] for a in kept}
    stats = json.loads((out / "lerobot" / "meta" / "stats.json").read_text())
    assert stats["action"]["min"][6] == -1.0 and stats["action"]["max"][6] == 1.0
    # again: nothing recorded, the same merge
    ld.main(argv)
    assert sum(len((sh / "attempts.jsonl").read_text().splitlines()) for sh in ld.shard_roots(out)) == 2
    assert LeRobotDataset(ld.REPO_ID, root=out / "lerobot").num_frames == ds.num_frames
    # a recording made in one process is not extended by shards
    single = tmp_path / "single"
    (single / "lerobot").mkdir(parents=True)
    with pytest.raises(SystemExit) as exc:
        ld.main(["--out", str(single), "--tasks", "0", "--init-states", "3", "--workers", "2"])
    assert "one process" in str(exc.value) and "\n" not in str(exc.value)
    capsys.readouterr()


def test_init_states_outside_the_benchmark_are_refused_in_one_line(tmp_path):
    with pytest.raises(SystemExit) as exc:
        ld.main(["--out", str(tmp_path / "x"), "--init-states", "48-52"])
    assert "0-49" in str(exc.value)
    assert not (tmp_path / "x").exists()


def test_sampled_placements_can_start_past_those_another_recording_holds():
    assert ld.episode_ids("20-21", 2) == [20, 21, 50, 51]
    assert ld.episode_ids("none", 3, sampled_from=40) == [90, 91, 92]  # a recording of --sampled 40 holds 50-89
    for args, named in [(("none", 0), "no episodes"), (("none", 2, -1), "--sampled-from"), (("3", -1), "--sampled")]:
        with pytest.raises(ValueError, match=named):
            ld.episode_ids(*args)
