"""The vision-override split: a LIBERO-object scene with another task's instruction and goal; the scripted expert
that reads the task from the scene's bddl carries it out, and success is the named object placed."""

import argparse

import numpy as np
import pytest

from cofact_sim import libero_conventions as le
from cofact_sim import libero_override as lo


@pytest.fixture(scope="module")
def tasks():
    return le.load_suite("object")


def test_the_rewritten_scene_keeps_its_objects_and_layout_and_takes_the_named_goal(tasks, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    scene, named = tasks[0], tasks[1]  # alphabet soup's scene, cream cheese named
    task = lo.override_task(scene, named)
    text, original = task.bddl_file.read_text(), scene.bddl_file.read_text()
    assert task.bddl_file.is_relative_to(tmp_path)
    assert task.instruction == named.instruction == "pick up the cream cheese and place it in the basket"
    assert lo.objects_of_interest(text) == ["cream_cheese_1", "basket_1"]
    assert "(In cream_cheese_1 basket_1_contain_region)" in text and "alphabet_soup_1 basket_1" not in text
    for key in ("objects", "fixtures", "init", "regions"):  # the scene itself is unchanged
        a, b = lo.block(text, key)
        oa, ob = lo.block(original, key)
        assert text[a:b] == original[oa:ob]
    assert task.init_states is scene.init_states and task.task_id == 0 and task.override_of == 1
    assert task.scene_goal == (("in", "alphabet_soup_1", "basket_1_contain_region"),)  # the goal it replaced
    assert lo.override_task(scene, named).bddl_file == task.bddl_file  # written once, the same file


def test_pairs_name_the_next_task_whose_object_is_in_the_scene_and_refuse_one_none_fits(tasks):
    assert lo.pairs(tasks, [0, 1]) == ((0, 1), (1, 0))
    assert all(lo.fits(tasks[s], tasks[n]) for s, n in lo.pairs(tasks, list(range(10))))
    # a scene without the other task's object: bbq sauce (3) is not in the cream cheese scene (1), nor is 1's in 3's
    assert not lo.fits(tasks[1], tasks[3])
    with pytest.raises(ValueError, match="no other task of --tasks has its object in task 1's scene") as err:
        lo.pairs(tasks, [1, 3])
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="the scene has no bbq_sauce_1"):
        lo.override_bddl(tasks[1].bddl_file.read_text(), tasks[3].bddl_file.read_text())


def test_the_command_line_plans_one_override_condition_and_refuses_mixing(tmp_path, monkeypatch):
    from cofact_sim import evaluation_settings
    from cofact_sim.libero_cli import plan_conditions
    from cofact_sim.libero_environment import LiberoEnvironment, add_arguments

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))

    def plan(*argv):
        p = argparse.ArgumentParser()
        add_arguments(p)
        ev = evaluation_settings.from_args(p.parse_args(["--suite", "object", *argv]), LiberoEnvironment.Options)
        return plan_conditions(ev.options, ev.seed)

    got = plan("--tasks", "0,1", "--override")
    assert got.override == ((0, 1), (1, 0)) and got.task_ids == [0, 1]
    assert [t.instruction for t in got.tasks[lo.CONDITION]] == [got.tasks[None][1].instruction,
                                                                 got.tasks[None][0].instruction]
    with pytest.raises(ValueError, match="--override runs alone"):
        plan("--tasks", "0,1", "--override", "--pro", "swap")


@pytest.mark.libero
@pytest.mark.timeout(900)
def test_the_expert_reading_the_override_scene_places_the_named_object_and_only_that_counts(tasks, tmp_path,
                                                                                            monkeypatch):
    from cofact_lab import libero_expert

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    le.seed_globally()
    task = lo.override_task(tasks[0], tasks[1])
    env = le.make_env(task)
    try:
        original = le.make_env(tasks[0])
        try:  # the same initial state puts every object where the scene's own task has it
            a, b = (libero_expert.reset_episode(e, t, 3) for e, t in ((env, task), (original, tasks[0])))
            for name in ("alphabet_soup_1", "cream_cheese_1"):
                assert np.allclose(a[f"{name}_pos"], b[f"{name}_pos"], atol=1e-3)
        finally:
            original.close()
        assert env.env.parsed_problem["goal_state"] == [["in", "cream_cheese_1", "basket_1_contain_region"]]
        result = libero_expert.run_episode(env, task, 3)
        assert result.success  # the override's goal holds: the cream cheese is in the basket
        # and the scene's own task (the alphabet soup in the basket) does not: only the named object counts
        assert not lo.goal_holds(env, task.scene_goal)
        assert lo.goal_holds(env, (("in", "cream_cheese_1", "basket_1_contain_region"),))
    finally:
        env.close()


def test_an_override_episode_through_the_client_records_whether_the_scene_task_was_done(server, tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "object", "--tasks", "0,1",
                           "--override", "--episodes", "1", "--max-steps", "5", "--port", str(server.port),
                           "--out", str(out), "--wait-s", "30"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    records = sorted((json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()),
                     key=lambda r: r["task_id"])
    assert [(r["condition"], r["task_id"], r["named_task"]) for r in records] == [("override", 0, 1),
                                                                                 ("override", 1, 0)]
    # five steps of a random-weight policy place nothing: neither the named object nor the scene's own
    assert [(r["success"], r["scene_task_done"]) for r in records] == [(False, False), (False, False)]
