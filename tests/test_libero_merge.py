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
    for roots, named in [([a, twice], "episode 20 is in both"), ([a, noisier], "other settings than"),
                         ([a], "two recordings"), ([a, tmp_path / "none"], "not a recording")]:
        with pytest.raises(SystemExit) as exc:
            lm.main(["--out", str(tmp_path / "out"), *map(str, roots)])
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
    assert lm.source_datasets(two) == [two / "shards" / "0" / "lerobot", two / "shards" / "1" / "lerobot"]
    more = write_libero_recording(tmp_path / "more", [(0, 90, 5)], size=16, seed=3, finalize_each=True).parent
    out = lm.merge(tmp_path / "all", [two, more])
    merged = LeRobotDataset(REPO_ID, root=tmp_path / "all" / "lerobot")
    assert (merged.meta.total_episodes, merged.num_frames) == (5, 17) == (out["episodes"], out["frames"])
    assert len({int(x) for x in merged.hf_dataset["episode_index"]}) == 5
