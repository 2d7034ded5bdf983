"""The guidance sweep's pieces: what a reach episode records for the out-of-distribution figures, the sweep's plan,
a cell's summary, and the report's figures across gamma."""


import numpy as np
import pytest

from cofact_sim import reach_world as rw


def reach_env(episode=3):
    from cofact_client.metadata import AppliedDefaults, ServerMetadata
    from cofact_sim.reach_env import ReachEnvironment
    from cofact_sim.simulator import EpisodeSpec

    meta = ServerMetadata(policy_type="pi05", checkpoint="x", image_keys=("top",), state_key="state",
                          prompt_key="prompt", cofact_key="cofact", action_dim=2, chunk_size=10, state_dim=4,
                          image_resolution=(64, 64), defaults=AppliedDefaults("none", 0.0, 0.0), modes=("none",))
    return ReachEnvironment(rw.WorldConfig(n_objects=2, n_colours=2, layout="slots"),
                            EpisodeSpec("conflict", 0, episode), meta, seed=7)


def test_a_reach_record_carries_the_executed_actions_and_how_far_the_gripper_ended_from_every_object():
    env = reach_env()
    target = env.scene.target_object.position
    far = np.array([2.0, -1.0, 9.0])  # outside the table: the world clips the move, the record keeps the command
    for _ in range(3):
        env.apply_action(far)
    while not env.done():
        env.apply_action(np.array([*target, 0.0]))
    rec = env.record()
    assert len(rec["executed_actions"]) == env.world.max_steps
    assert rec["executed_actions"][0] == [2.0, -1.0]
    assert rec["executed_actions"][-1] == [round(float(target[0]), 4), round(float(target[1]), 4)]
    nearest = min(np.linalg.norm(env.scene.gripper - o.position) for o in env.scene.objects)
    assert rec["nearest_object_distance"] == pytest.approx(nearest) and nearest <= env.world.success_radius
    env.reset()  # a new episode starts with no executed actions
    assert env.record()["executed_actions"] == []


def test_the_plan_runs_none_first_then_matched_opg_and_cfg_pairs_and_always_names_gamma_and_beta():
    from cofact_lab.reach_sweep import GAMMAS, plan

    cells = plan(["reach-plain", "reach"], [7, 8], ["conflict", "aligned"], ["core", "ccr"])
    first = [c for c in cells if c.seed == 7 and c.split == "conflict" and c.model == "reach-plain"]
    assert first[0].arm.name == "none_g0_b0" and first[0].arm.mode == "none"
    core = [c.arm for c in first[1:1 + 2 * len(GAMMAS)]]
    assert [(a.label, a.gamma) for a in core[:4]] == [("opg", 0.0), ("cfg", 0.0), ("opg", 0.5), ("cfg", 0.5)]
    assert all(a.beta == 0.0 for a in core)
    # every seed's whole plan before the next seed's; no cell twice (none is shared by both tiers)
    assert max(i for i, c in enumerate(cells) if c.seed == 7) < min(i for i, c in enumerate(cells) if c.seed == 8)
    assert len(cells) == len(set(cells))
    ccr = {(c.arm.label, c.arm.gamma, c.arm.beta) for c in cells if c.arm.label in ("ccr", "opg+ccr")}
    assert ccr == {("ccr", 0.0, 0.15), ("ccr", 0.0, 0.5), ("ccr", 0.0, 1.0),
                   ("opg+ccr", 2.0, 0.15), ("opg+ccr", 2.0, 0.5), ("opg+ccr", 2.0, 1.0)}
    with pytest.raises(ValueError, match="unknown tier 'bogus'"):
        plan(["reach"], [7], ["conflict"], ["bogus"])


def test_a_cell_summary_counts_actions_outside_the_training_range_and_episodes_ending_on_no_object():
    from cofact_lab.reach_sweep import cell_summary

    inside = [[0.5, 0.5]] * 4
    records = [
        {"episode": 1, "success": True, "executed_actions": inside, "nearest_object_distance": 0.02,
         "ended_on_dominant": False, "seam_mean": 0.1, "seam_max": 0.2, "jerk_mean": 0.0},
        {"episode": 0, "success": False, "executed_actions": [[0.5, 0.5], [0.9, 0.5], [0.5, 0.1], [0.5, 0.5]],
         "nearest_object_distance": 0.3, "ended_on_dominant": False, "seam_mean": 0.3, "seam_max": 0.4,
         "jerk_mean": None},
    ]
    s = cell_summary(records, ([0.2, 0.2], [0.8, 0.8]), radius=0.1)
    assert s["outcomes"] == "01" and s["successes"] == 1 and s["success"] == 0.5
    assert s["actions"] == 8 and s["actions_outside_training_range"] == pytest.approx(2 / 8)
    assert s["mean_distance_outside"] == pytest.approx((0.1 + 0.1) / 8)
    assert s["ended_on_no_object"] == 0.5 and s["ended_on_dominant"] == 0.0
    assert s["seam_mean"] == pytest.approx(0.2) and s["jerk2_mean"] == 0.0
    assert s["jerk3_mean"] == pytest.approx(np.mean([0.0, np.linalg.norm(np.diff(
        np.array(records[1]["executed_actions"]), n=3, axis=0))]))


def test_the_bundled_models_training_action_range_is_read_from_their_statistics():
    from cofact_lab.reach_sweep import training_action_range

    lo, hi = training_action_range("reach-plain")
    # the expert's targets are object positions on the four slots (centres 0.25 / 0.75, jitter 0.03, noise 0.005)
    assert all(0.19 < v < 0.22 for v in lo) and all(0.78 < v < 0.81 for v in hi)


def test_the_stratified_difference_pools_every_strata_discordant_episodes():
    from cofact_client.paired_stats import mcnemar_exact, paired_difference, stratified_difference

    a1, b1 = {0: True, 1: False, 2: False, 3: True}, {0: True, 1: True, 2: True, 3: False}
    a2, b2 = {0: False, 1: False}, {0: True, 1: False}
    one = stratified_difference([(a1, b1)])
    assert one.difference == paired_difference(a1, b1).difference and one.p_value == paired_difference(a1, b1).p_value
    both = stratified_difference([(a1, b1), (a2, b2)])
    assert (both.strata, both.episodes, both.only_a, both.only_b) == (2, 6, 1, 3)
    assert both.difference == pytest.approx(2 / 6) and both.p_value == mcnemar_exact(1, 3)
    assert both.ci95[0] <= both.difference <= both.ci95[1]
    with pytest.raises(ValueError, match="no episodes in common"):
        stratified_difference([({0: True}, {1: True})])


def sweep_cell(label, gamma, successes, seed=7, split="conflict", beta=0.0, n=20):
    return {"model": "reach-plain", "seed": seed, "split": split, "label": label, "gamma": gamma, "beta": beta,
            "episodes": n, "successes": successes, "outcomes": "1" * successes + "0" * (n - successes)}


def test_a_modes_best_gamma_and_the_range_above_none_leave_out_what_is_not_guidance():
    from cofact_lab.reach_sweep_report import Sweep, best_and_range

    cells = [sweep_cell("none", 0.0, 10)]
    cells += [sweep_cell("opg", g, k) for g, k in ((0.0, 10), (1.0, 12), (2.0, 15), (5.0, 15), (7.0, 9), (10.0, 16))]
    # cfg's gamma 0 (the instruction removed) and 1 (none itself) are no guidance, whatever they score
    cells += [sweep_cell("cfg", g, k) for g, k in ((0.0, 19), (1.0, 10), (2.0, 11), (5.0, 9), (10.0, 12))]
    sw = Sweep(cells)
    opg = best_and_range(sw, "reach-plain", "conflict", "opg", 7)
    # the best gamma stands alone; the widest run above none is another
    assert opg["gamma"] == 10.0 and opg["success"] == (16, 20) and opg["vs_none"][0] == pytest.approx(0.3)
    assert opg["runs"] == [(1.0, 5.0), (10.0, 10.0)] and opg["range"] == (1.0, 5.0)
    cfg = best_and_range(sw, "reach-plain", "conflict", "cfg", 7)
    assert cfg["gamma"] == 10.0 and cfg["runs"] == [(2.0, 2.0), (10.0, 10.0)] and cfg["range"] == (10.0, 10.0)
    worse = Sweep([sweep_cell("none", 0.0, 10), sweep_cell("sub", 1.0, 2)])
    assert best_and_range(worse, "reach-plain", "conflict", "sub", 7)["range"] is None


def test_pooled_over_seeds_is_stratified_and_needs_every_seed():
    from cofact_lab.reach_sweep_report import POOLED, Sweep

    cells = [sweep_cell("none", 0.0, 10, seed=s) for s in (7, 8)] + [sweep_cell("opg", 5.0, 14, seed=7)]
    sw = Sweep(cells)
    assert sw.success("reach-plain", "conflict", "opg", 5.0, 0.0, POOLED) is None  # seed 8's cell did not run
    sw = Sweep(cells + [sweep_cell("opg", 5.0, 12, seed=8)])
    assert sw.success("reach-plain", "conflict", "opg", 5.0, 0.0, POOLED) == (26, 40)
    diff, ci, p, episodes = sw.against("reach-plain", "conflict", "opg", 5.0, 0.0, POOLED)
    assert episodes == 40 and diff == pytest.approx(6 / 40) and ci[0] <= diff <= ci[1]


def test_the_premise_probe_finds_a_planted_direction_and_measures_its_share_in_a_basis():
    from cofact_lab.reach_ccr_premise import probe_accuracy, probe_direction, share_in_basis

    rng = np.random.default_rng(0)
    y = rng.random(400) < 0.5
    planted = np.array([0.0, 0.6, 0.8, 0.0])
    x = rng.normal(0, 1, (400, 4)) + 3 * np.outer(y, planted)
    w = probe_direction(x, y)
    assert abs(w @ planted) > 0.95 and probe_accuracy(x, y) > 0.9
    assert probe_accuracy(rng.normal(0, 1, (400, 4)), y) < 0.65  # nothing to find: chance
    # a basis holding e1 and e2 (one sample) and only e3 (another, its unused column zero)
    basis = np.zeros((2, 4, 2))
    basis[0, 1, 0] = basis[0, 2, 1] = 1.0
    basis[1, 3, 0] = 1.0
    np.testing.assert_allclose(share_in_basis(planted, basis), [1.0, 0.0])


def test_the_report_lists_every_planned_cell_without_a_record_as_not_run():
    from cofact_lab.reach_sweep import plan
    from cofact_lab.reach_sweep_report import Sweep, not_run

    expected = plan(["reach-plain"], [7], ["conflict"], ["addsub"])  # none, then add and sub at 0.5, 1, 2
    ran = [sweep_cell("none", 0.0, 10), sweep_cell("add", 0.5, 3), sweep_cell("sub", 2.0, 1)]
    missing = {(c.arm.label, c.arm.gamma) for c in not_run(Sweep(ran), expected)}
    assert missing == {("sub", 0.5), ("add", 1.0), ("sub", 1.0), ("add", 2.0)}
