"""libero_merge: recordings merged into one dataset for a training run on all of them."""

import json

import numpy as np
import pytest

from cofact_lab import libero_merge as lm
from conftest import write_libero_recording


def _stats(root):
    return json.loads((root / "meta" / "stats.json").read_text())


def test_recordings_merge_into_one_dataset_with_statistics_over_all_frames(tmp_path):
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cofact_lab.libero_dataset import REPO_ID

    a = write_libero_recording(tmp_path / "a", [(0, 20, 5), (1, 20, 4)], size=16, seed=0).parent
    b = write_libero_recording(tmp_path / "b", [(0, 90, 6)], size=16, seed=1).parent
    out = lm.merge(tmp_path / "ab", [a, b])
    merged = LeRobotDataset(REPO_ID, root=tmp_path / "ab" / "lerobot")
    assert (merged.meta.total_episodes, merged.num_frames) == (3, 15) == (out["episodes"], out["frames"])
    assert out["per_task"][0]["n"] == 2 and out["per_task"][1]["n"] == 1
    actions = np.concatenate([np.stack(pq.read_table(f, columns=["action"]).column("action").to_numpy(
        zero_copy_only=False)) for f in (tmp_path / "ab" / "lerobot" / "data").rglob("*.parquet")])
    assert actions.shape == (15, 7)
    np.testing.assert_allclose(_stats(tmp_path / "ab" / "lerobot")["action"]["mean"], actions.mean(0), atol=1e-5)
    assert np.abs(np.asarray(_stats(a / "lerobot")["action"]["mean"]) - actions.mean(0)).max() > 1e-3
    assert len((tmp_path / "ab" / "attempts.jsonl").read_text().splitlines()) == 3


def test_recordings_that_cannot_merge_are_refused_in_one_line(tmp_path):
    a = write_libero_recording(tmp_path / "a", [(0, 20, 3)], size=16).parent
    twice = write_libero_recording(tmp_path / "twice", [(0, 20, 3)], size=16).parent
    settings = {**json.loads((a / "cofact_libero.json").read_text()), "noise": 0.3}
    noisier = write_libero_recording(tmp_path / "noisier", [(0, 91, 3)], size=16, settings=settings).parent
    for roots, flags, named in [([a, twice], [], "episode 20 (seed 7) is in both"),
                                ([a, noisier], [], "other settings than"), ([a], [], "two recordings"),
                                ([a, tmp_path / "none"], [], "not a recording"),
                                ([a], ["--episodes", "50-99"], "no kept episode is numbered 50 to 99"),
                                ([a], ["--episodes", "twenty"], "--episodes 'twenty': episode numbers")]:
        with pytest.raises(SystemExit) as exc:
            lm.main(["--out", str(tmp_path / "out"), *flags, *map(str, roots)])
        assert named in str(exc.value) and "\n" not in str(exc.value)
    assert not (tmp_path / "out").exists()


def test_a_recording_made_in_processes_merges_from_its_shards(tmp_path):
    """A merge of a merge fails in lerobot 0.6.1 (FileNotFoundError on meta/episodes); the shards merge."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cofact_lab.libero_dataset import REPO_ID

    two = tmp_path / "two"
    for k, episodes in enumerate([[(0, 20, 3), (0, 22, 3)], [(1, 20, 4), (1, 22, 2)]]):
        write_libero_recording(two / "shards" / str(k), episodes, size=16, seed=k, finalize_each=True)
    lm.merge(two, [two / "shards" / "0", two / "shards" / "1"])  # what the recorder's --workers does
    assert lm.source_datasets(two) == [two / "shards" / "0", two / "shards" / "1"]
    more = write_libero_recording(tmp_path / "more", [(0, 90, 5)], size=16, seed=3, finalize_each=True).parent
    out = lm.merge(tmp_path / "all", [two, more])
    merged = LeRobotDataset(REPO_ID, root=tmp_path / "all" / "lerobot")
    assert (merged.meta.total_episodes, merged.num_frames) == (5, 17) == (out["episodes"], out["frames"])
    assert len({int(x) for x in merged.hf_dataset["episode_index"]}) == 5


def _actions(dataset_root):
    import pyarrow.parquet as pq

    tables = [pq.read_table(f, columns=["episode_index", "action"]) for f in sorted(dataset_root.rglob("*.parquet"))
              if "data" in f.parts]
    return [np.stack(t.column("action").to_numpy(zero_copy_only=False)) for t in tables]


def test_the_same_states_under_another_seed_merge_and_the_merge_names_both_seeds(tmp_path):
    a = write_libero_recording(tmp_path / "a", [(0, 20, 3), (1, 20, 4)], size=16, seed=0).parent
    settings = {**json.loads((a / "cofact_libero.json").read_text()), "seed": 8}
    b = write_libero_recording(tmp_path / "b", [(0, 20, 5), (1, 20, 2)], size=16, seed=1, settings=settings).parent
    out = lm.merge(tmp_path / "ab", [a, b])
    assert (out["episodes"], out["frames"]) == (4, 14)
    assert json.loads((tmp_path / "ab" / "cofact_libero.json").read_text())["seed"] == [7, 8]
    rows = [json.loads(line) for line in (tmp_path / "ab" / "attempts.jsonl").read_text().splitlines()]
    assert [(r["seed"], r["task_id"], r["episode"]) for r in rows] == [(7, 0, 20), (7, 1, 20), (8, 0, 20), (8, 1, 20)]
    with pytest.raises(ValueError, match="episode 20 \\(seed 8\\) is in both"):  # a merge names its episodes' seeds
        lm.check_recordings([tmp_path / "ab", b])


def test_episodes_keeps_only_those_numbers_the_frames_theirs(tmp_path):
    """--episodes 20-49: the benchmark's states kept, the sampled placements (50 on) left out, from a recording
    made in one process and from one made in processes alike; the frames kept are the episodes' own."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cofact_lab.libero_dataset import REPO_ID

    one = write_libero_recording(tmp_path / "one", [(0, 20, 3), (0, 55, 4), (1, 21, 5), (1, 60, 6)], size=16,
                                 seed=0, finalize_each=True)
    src = np.concatenate(_actions(one))
    two = tmp_path / "two"
    for k, episodes in enumerate([[(0, 22, 2), (0, 70, 3)], [(1, 71, 4), (1, 23, 5)]]):
        write_libero_recording(two / "shards" / str(k), episodes, size=16, seed=10 + k, finalize_each=True)
    lm.merge(two, [two / "shards" / "0", two / "shards" / "1"])
    shard_src = [np.concatenate(_actions(two / "shards" / str(k) / "lerobot")) for k in range(2)]
    out = lm.merge(tmp_path / "kept", [one.parent, two], episodes=list(range(20, 50)))
    merged = LeRobotDataset(REPO_ID, root=tmp_path / "kept" / "lerobot")
    assert (merged.meta.total_episodes, merged.num_frames) == (4, 15) == (out["episodes"], out["frames"])
    assert [int(n) for n in merged.meta.episodes["length"]] == [3, 5, 2, 5]
    expected = np.concatenate([src[0:3], src[7:12], shard_src[0][0:2], shard_src[1][4:9]])
    np.testing.assert_allclose(np.concatenate(_actions(tmp_path / "kept" / "lerobot")), expected)
    rows = [json.loads(line) for line in (tmp_path / "kept" / "attempts.jsonl").read_text().splitlines()]
    assert sorted((r["task_id"], r["episode"]) for r in rows) == [(0, 20), (0, 22), (1, 21), (1, 23)]
    assert not (tmp_path / "kept" / "kept").exists()
