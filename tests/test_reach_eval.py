"""The reach benchmark's measuring instruments: paired statistics, the word-swap probe, paired request seeds."""

import numpy as np
import pytest

from cofact_client.paired_stats import mcnemar_exact, paired_difference, wilson
from cofact_lab.reach_probe import chosen_object, swapped_instruction
from cofact_sim import reach_world as rw


def test_mcnemar_exact_matches_the_binomial_tail():
    assert mcnemar_exact(0, 10) == pytest.approx(2 / 2**10)
    assert mcnemar_exact(3, 7) == mcnemar_exact(7, 3) == pytest.approx(2 * (1 + 10 + 45 + 120) / 2**10)
    assert mcnemar_exact(5, 5) == 1.0 and mcnemar_exact(0, 0) == 1.0


def test_paired_difference_counts_discordant_episodes_only():
    a = {e: e % 2 == 0 for e in range(100)}  # 50% success
    b = dict(a)
    for e in range(1, 40, 2):  # 20 of a's failures become successes, nothing else changes
        b[e] = True
    d = paired_difference(a, b)
    assert (d.episodes, d.only_a, d.only_b) == (100, 0, 20)
    assert d.difference == pytest.approx(0.2) and d.ci95[0] > 0.1 and d.ci95[1] < 0.3 and d.significant
    same = paired_difference(a, a)
    assert same.difference == 0 and same.p_value == 1.0 and not same.significant
    with pytest.raises(ValueError, match="no episodes in common"):
        paired_difference({0: True}, {1: True})


def test_wilson_interval_brackets_the_rate():
    lo, hi = wilson(90, 100)
    assert lo < 0.9 < hi and hi - lo < 0.15 and wilson(0, 10)[0] == 0.0


def test_swapped_instruction_names_the_dominant_object_and_nothing_else_changes():
    world = rw.WorldConfig(n_objects=2, n_colours=2, layout="slots")
    rng = np.random.default_rng(0)
    for _ in range(20):
        scene = rw.sample_scene(world, "conflict", rng)
        swapped = swapped_instruction(scene)
        named = [o for o in scene.objects if o.colour in swapped.split()]
        assert named == [scene.objects[scene.dominant]]
        assert swapped.replace(scene.objects[scene.dominant].colour, scene.target_object.colour) == scene.instruction


def test_chosen_object_is_where_the_chunk_ends():
    world = rw.WorldConfig(n_objects=2, n_colours=2, layout="slots")
    scene = rw.sample_scene(world, "conflict", np.random.default_rng(1))
    for i, obj in enumerate(scene.objects):
        chunk = np.linspace(scene.gripper, obj.position, world.chunk)
        assert chosen_object(scene, chunk, world) == i
    delta = rw.WorldConfig(n_objects=2, n_colours=2, layout="slots", action_space="delta")
    moves = np.repeat(((scene.target_object.position - scene.gripper) / world.chunk)[None], world.chunk, axis=0)
    assert chosen_object(scene, moves, delta) == scene.target


def test_request_seeds_pair_episodes_across_interventions():
    from cofact_sim.reach_env import request_seed

    seeds = {request_seed(7, s, e, t) for s in ("aligned", "conflict") for e in range(20) for t in range(0, 30, 5)}
    assert len(seeds) == 2 * 20 * 6  # distinct per split, episode and step
    assert request_seed(7, "conflict", 3, 10) == request_seed(7, "conflict", 3, 10)
    assert request_seed(8, "conflict", 3, 10) != request_seed(7, "conflict", 3, 10)


def test_a_splits_scene_and_request_seeds_hold_one_number():
    """One table numbers the evaluation splits: an episode's scene holds its number, its requests' noise the number
    plus one (the place among all splits the recorded figures were drawn with)."""
    from cofact_sim.reach_env import ReachEnvironment, request_seed
    from cofact_sim.simulator import EpisodeSpec

    world = rw.WorldConfig()
    for number, split in enumerate(rw.EVAL_SPLITS):
        assert rw.eval_split_number(split) == number
        env = ReachEnvironment(world, EpisodeSpec(split, 0, 3), None, seed=7)
        assert repr(env.scene) == repr(rw.sample_scene(world, split, np.random.default_rng([7, number, 3])))
        assert request_seed(7, split, 3, 5) == int(np.random.SeedSequence([7, number + 1, 3, 5]).generate_state(1)[0])
        assert number + 1 == rw.SPLITS.index(split)  # the noise every recorded figure was measured with
    with pytest.raises(ValueError, match="unknown evaluation split 'train'"):
        rw.eval_split_number("train")


def test_bundled_control_follows_the_words_and_the_bundled_fine_tunes_are_confounded():
    """The calibration anyone can rerun: reach-control binds colour words, reach and reach-plain (confounded) mostly
    do not; both fine-tunes start from the same save of the control's run, in the same world and schedule."""
    import json

    from cofact_lab.reach_probe import PROBE_BAR, probe_checkpoint
    from cofact_server.model.checkpoints.loading import BUNDLED

    control = probe_checkpoint("reach-control", scenes=10, seeds=2)
    assert control.swap_changes_pick >= PROBE_BAR and control.follows_instruction >= PROBE_BAR
    for name in ("reach", "reach-plain"):
        model = probe_checkpoint(name, scenes=10, seeds=2)
        # below the bar the control clears, and to the dominant object whenever the word names it
        assert model.follows_instruction < PROBE_BAR and model.follows_swapped > 0.8, name
    records = {name: json.loads((BUNDLED[name] / "cofact_world.json").read_text())
               for name in ("reach", "reach-plain", "reach-control")}
    assert records["reach-control"]["world"]["confounder_rate"] == 0 and not records["reach-control"]["train_ccr"]
    assert records["reach"]["train_ccr"] and not records["reach-plain"]["train_ccr"]
    assert records["reach-plain"]["language_dropout"] == 0 and records["reach"]["language_dropout"] > 0
    schedule = ("steps", "lr", "batch_size", "episodes", "seed")
    assert {k: records["reach-plain"][k] for k in schedule} == {k: records["reach"][k] for k in schedule}
    starts = [records[name]["init_from"] for name in ("reach", "reach-plain")]
    assert starts[0]["steps"] == starts[1]["steps"] and starts[0]["probe"] == starts[1]["probe"]
    assert all(start["confounder_rate"] == 0 and not start["train_ccr"] for start in starts)
    same_world = {k: v for k, v in records["reach"]["world"].items() if k != "confounder_rate"}
    for name in ("reach-plain", "reach-control"):
        assert same_world == {k: v for k, v in records[name]["world"].items() if k != "confounder_rate"}, name
    assert records["reach-plain"]["world"] == records["reach"]["world"]
