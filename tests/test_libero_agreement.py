"""libero_agreement: which episodes several policies win, and whether some episodes are easier beyond chance."""

import json

import numpy as np
import pytest

from cofact_sim import libero_agreement as agr


def _run(path, checkpoint, outcomes):
    path.mkdir(parents=True)
    with (path / "episodes.jsonl").open("w") as f:
        for (task, episode), success in outcomes.items():
            f.write(json.dumps({"suite": "object", "condition": "none", "task_id": task, "episode": episode,
                                "success": success, "mode": "none", "gamma": 0.0, "beta": 0.0}) + "\n")
    (path / "run.json").write_text(json.dumps({"server": {"checkpoint": f"/x/checkpoints/{checkpoint}"}}))
    return path


def test_policies_that_win_the_same_episodes_are_told_from_chance(tmp_path, capsys):
    easy = {(t, e): e < 4 for t in (0, 1) for e in range(12)}  # every policy wins states 0-3 of both tasks
    runs = [_run(tmp_path / name, name, easy) for name in ("a", "b", "c")]
    assert agr.main([str(r) for r in runs] + ["--permutations", "2000", "--out", str(tmp_path / "rep")]) == 0
    result = json.loads((tmp_path / "rep" / "agreement.json").read_text())
    assert result["episodes"] == 24 and result["rows"] == 3
    assert result["episodes_won_by_k_rows"] == [16, 0, 0, 8]  # all or nothing
    # shuffled, three rows of 4/12 a task rarely meet: the expected histogram keeps 24 episodes and 24 wins
    expected = np.array(result["expected_if_no_episode_is_easier"])
    assert expected.sum() == pytest.approx(24) and (expected * np.arange(4)).sum() == pytest.approx(24)
    assert expected[3] < 2 and result["p_value"] < 0.001
    assert result["grid"]["a: none"] == [[0, 0], [0, 1], [0, 2], [0, 3], [1, 0], [1, 1], [1, 2], [1, 3]]
    assert (tmp_path / "rep" / "agreement.png").is_file()
    assert "permutation p = " in capsys.readouterr().out


def test_disjoint_wins_are_not_called_easy_episodes(tmp_path):
    # each policy wins its own third of the episodes: fewer shared wins than chance, p near 1
    runs = [_run(tmp_path / name, name, {(0, e): e % 3 == i for e in range(12)}) for i, name in enumerate("abc")]
    rows, episodes, wins = agr.outcome_grid(agr.load_records(runs), "none")
    assert rows == ["a: none", "b: none", "c: none"] and len(episodes) == 12 and wins.sum() == 12
    result = agr.agreement(wins, np.zeros(12, dtype=int), permutations=2000)
    assert result["variance_of_wins_per_episode"] == 0.0 and result["p_value"] > 0.9
    assert result["episodes_won_by_k_rows"] == [0, 12, 0, 0]


def test_the_shuffle_keeps_each_rows_successes_per_task():
    wins = np.array([[1, 1, 0, 0, 1, 0], [0, 1, 0, 1, 1, 1]], dtype=bool)
    tasks = np.array([0, 0, 0, 1, 1, 1])
    result = agr.agreement(wins, tasks, permutations=500)
    # wins per row are fixed, so the mean win count per episode under the null is the observed one
    expected = np.array(result["expected_if_no_episode_is_easier"])
    assert (expected * np.arange(3)).sum() == pytest.approx(wins.sum(), abs=1e-2)


def test_one_run_alone_or_unshared_episodes_are_one_line(tmp_path, capsys):
    one = _run(tmp_path / "a", "a", {(0, 0): True})
    assert agr.main([str(one), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err
    assert "needs runs of at least two" in err and err.count("\n") == 1
    other = _run(tmp_path / "b", "b", {(0, 1): True})
    assert agr.main([str(one), str(other), "--out", str(tmp_path / "rep")]) == 2
    assert "share no episode" in capsys.readouterr().err
