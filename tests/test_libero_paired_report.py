"""libero_paired_report: success per condition, task and intervention, and each intervention paired against none."""

import json

import pytest

from cofact_client.paired_stats import mcnemar_exact
from cofact_sim import libero_paired_report as rep


def _run(path, mode, gamma, beta, outcomes, condition="none", scene_done=None, seams=None):
    path.mkdir(parents=True)
    with (path / "episodes.jsonl").open("w") as f:
        for (task, episode), success in outcomes.items():
            extra = {"scene_task_done": scene_done[(task, episode)]} if scene_done else {}
            if seams:
                extra |= {"seam_mean": seams[(task, episode)], "jerk_mean": 2 * seams[(task, episode)]}
            f.write(json.dumps({"suite": "object", "condition": condition, "task_id": task, "episode": episode,
                                "success": success, "mode": mode, "gamma": gamma, "beta": beta, **extra}) + "\n")
    return path


def test_rates_per_task_and_the_pairing_against_none(tmp_path, capsys):
    none = {(t, e): e < 2 + t for t in (0, 1) for e in range(5)}  # task 0: 2/5, task 1: 3/5
    opg = {(t, e): e < 4 for t in (0, 1) for e in range(5)}  # 4/5 each: 3 episodes gained, none lost
    runs = [_run(tmp_path / "none", "none", 0.0, 0.0, none), _run(tmp_path / "opg", "opg", 2.0, 0.0, opg),
            _run(tmp_path / "override", "none", 0.0, 0.0, {(0, 0): True}, condition="pro:task")]
    assert rep.main([str(r) for r in runs] + ["--out", str(tmp_path / "report")]) == 0
    t = json.loads((tmp_path / "report" / "paired.json").read_text())
    base = t["conditions"]["none"]
    assert base["tasks"] == ["0", "1"] and list(base["rows"]) == ["none", "opg"]
    assert base["rows"]["none"]["tasks"]["0"]["successes"] == 2 and base["rows"]["none"]["tasks"]["1"]["successes"] == 3
    assert base["rows"]["none"]["tasks"]["all"]["episodes"] == 10
    assert {(t, e): bool(k) for t, e, k in base["rows"]["none"]["outcomes"]} == none  # each episode, to pair later
    paired = base["rows"]["opg"]["paired_to_none"]["all"]
    assert paired["difference"] == pytest.approx(0.3) and paired["episodes"] == 10
    assert paired["mcnemar_p"] == pytest.approx(mcnemar_exact(0, 3))
    assert base["rows"]["opg"]["paired_to_none"]["1"]["difference"] == pytest.approx(0.2)
    assert "paired_to_none" not in t["conditions"]["pro:task"]["rows"]["none"]  # nothing to pair it with
    out = capsys.readouterr().out
    assert "| opg | 4/5 (80%" in out and "+30.0" in out and (tmp_path / "report" / "paired.png").is_file()


def test_the_override_split_counts_episodes_that_did_the_scenes_own_task(tmp_path, capsys):
    outcomes = {(0, e): e == 0 for e in range(4)}
    scene_done = {(0, e): e in (1, 2) for e in range(4)}  # two of the three failures placed the scene's object
    run = _run(tmp_path / "override", "none", 0.0, 0.0, outcomes, condition="override", scene_done=scene_done)
    plain = _run(tmp_path / "plain", "none", 0.0, 0.0, outcomes)
    assert rep.main([str(run), str(plain), "--out", str(tmp_path / "report")]) == 0
    t = json.loads((tmp_path / "report" / "paired.json").read_text())
    done = t["conditions"]["override"]["rows"]["none"]["scene_task_done"]
    assert (done["successes"], done["episodes"]) == (2, 4)
    assert "scene_task_done" not in t["conditions"]["none"]["rows"]["none"]
    out = capsys.readouterr().out
    assert "the scene's own task done instead" in out and "| 2/4 (50%" in out
    assert out.count("the scene's own task done instead") == 1  # only the override condition has the column


def test_a_folder_without_episodes_is_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert rep.main([str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "no episodes.jsonl" in err and err.count("\n") == 1


def test_each_row_carries_the_mean_seam_and_jerk_of_its_episodes(tmp_path, capsys):
    outcomes = {(0, e): e == 0 for e in range(4)}
    none = _run(tmp_path / "none", "none", 0.0, 0.0, outcomes, seams={(0, e): 0.5 for e in range(4)})
    cfg = _run(tmp_path / "cfg", "cfg", 5.0, 0.0, outcomes, seams={(0, e): 1.0 + e for e in range(4)})  # mean 2.5
    quiet = _run(tmp_path / "opg", "opg", 2.0, 0.0, outcomes)  # a run without the figures: an empty cell
    assert rep.main([str(none), str(cfg), str(quiet), "--out", str(tmp_path / "report")]) == 0
    rows = json.loads((tmp_path / "report" / "paired.json").read_text())["conditions"]["none"]["rows"]
    assert rows["none"]["smoothness"]["seam_mean"] == {"mean": 0.5, "episodes": 4}
    assert rows["cfg (gamma 5, beta 0)"]["smoothness"]["seam_mean"]["mean"] == pytest.approx(2.5)
    assert rows["cfg (gamma 5, beta 0)"]["smoothness"]["jerk_mean"]["mean"] == pytest.approx(5.0)
    assert "smoothness" not in rows["opg"]
    out = capsys.readouterr().out
    assert "seam (mean) | jerk (mean) |" in out and "| 2.500 | 5.000 |" in out and "| opg | " in out


def _served(run, checkpoint):
    (run / "run.json").write_text(json.dumps({"server": {"checkpoint": checkpoint}}))
    return run


def test_runs_of_two_checkpoints_pair_within_each_and_across_on_the_same_intervention(tmp_path, capsys):
    plain_none = {(0, e): e < 2 for e in range(6)}  # 2/6
    recipe_none = {(0, e): e < 5 for e in range(6)}  # 5/6: 3 gained against the plain checkpoint
    recipe_opg = {(0, e): e < 4 for e in range(6)}  # 4/6: 1 lost against its own none
    save = "/x/runs/libero/train_cofact/train/checkpoints/004000/pretrained_model"
    runs = [_served(_run(tmp_path / "plain", "none", 0.0, 0.0, plain_none), "/x/checkpoints/libero-object"),
            _served(_run(tmp_path / "rnone", "none", 0.0, 0.0, recipe_none), save),
            _served(_run(tmp_path / "ropg", "opg", 2.0, 0.0, recipe_opg), save)]
    assert rep.main([str(r) for r in runs] + ["--out", str(tmp_path / "report")]) == 0
    rows = json.loads((tmp_path / "report" / "paired.json").read_text())["conditions"]["none"]["rows"]
    assert list(rows) == ["libero-object: none", "train_cofact@004000: none", "train_cofact@004000: opg"]
    across = rows["train_cofact@004000: none"]["paired_to_policy"]
    assert across["against"] == "libero-object" and across["tasks"]["all"]["difference"] == pytest.approx(0.5)
    assert across["tasks"]["all"]["mcnemar_p"] == pytest.approx(mcnemar_exact(0, 3))
    own = rows["train_cofact@004000: opg"]["paired_to_none"]["all"]  # against its own checkpoint's none
    assert own["difference"] == pytest.approx(-1 / 6) and own["episodes"] == 6
    assert "paired_to_policy" not in rows["train_cofact@004000: opg"]  # the first checkpoint ran no opg
    assert "paired_to_none" not in rows["train_cofact@004000: none"]
    out = capsys.readouterr().out
    assert "paired to libero-object (all) |" in out and "+50.0" in out


def test_runs_of_one_checkpoint_keep_rows_named_by_intervention_alone(tmp_path):
    runs = [_served(_run(tmp_path / n, m, g, 0.0, {(0, 0): True}), "/x/libero-object")
            for n, m, g in (("none", "none", 0.0), ("opg", "opg", 2.0))]
    records = rep.load_records(runs)
    assert sorted(r["row"] for r in records) == ["none", "opg"] and {r["policy"] for r in records} == {"libero-object"}


def test_one_checkpoint_served_with_another_noise_scale_is_another_row(tmp_path):
    sampled = {(0, e): e < 2 for e in range(6)}  # 2/6, a server that published no noise scale (pi0.5's own)
    zero = {(0, e): e < 5 for e in range(6)}  # 5/6 from the same checkpoint sampled from zero noise
    first = _served(_run(tmp_path / "t1", "none", 0.0, 0.0, sampled), "/x/checkpoints/libero-object")
    second = _run(tmp_path / "t0", "none", 0.0, 0.0, zero)
    (second / "run.json").write_text(json.dumps({"server": {"checkpoint": "/x/checkpoints/libero-object",
                                                            "noise_scale": 0.0}}))
    rows = rep.table(rep.load_records([first, second]))["conditions"]["none"]["rows"]
    assert list(rows) == ["libero-object (noise_scale 1.0): none", "libero-object (noise_scale 0.0): none"]
    across = rows["libero-object (noise_scale 0.0): none"]["paired_to_policy"]
    assert across["tasks"]["all"]["difference"] == pytest.approx(3 / 6)


def test_one_checkpoint_run_with_other_replan_steps_is_another_row_paired_against_the_first(tmp_path):
    every5 = {(0, e): e < 2 for e in range(6)}  # 2/6
    every2 = {(0, e): e < 4 for e in range(6)}  # 4/6: 2 gained on the same episodes
    runs = []
    for name, replan, outcomes in (("r5", 5, every5), ("r2", 2, every2)):
        run = _served(_run(tmp_path / name, "none", 0.0, 0.0, outcomes), "/x/checkpoints/libero-object")
        (run / "settings.json").write_text(json.dumps({"mode": "none", "gamma": 0.0, "beta": 0.0, "max_steps": 280,
                                                       "replan_steps": replan, "seed": 7}))
        runs.append(run)
    rows = rep.table(rep.load_records(runs))["conditions"]["none"]["rows"]
    assert list(rows) == ["libero-object (replan_steps 5): none", "libero-object (replan_steps 2): none"]
    across = rows["libero-object (replan_steps 2): none"]["paired_to_policy"]
    assert across["against"] == "libero-object (replan_steps 5)"
    assert across["tasks"]["all"]["difference"] == pytest.approx(2 / 6)
    assert rows["libero-object (replan_steps 5): none"]["tasks"]["all"]["successes"] == 2  # neither run overwrote
