"""Pushes off the expert's path (`cofact-make-libero-dataset --pushes`): seeded, only while the hand travels, the
recorded action the expert's own; in a real LIBERO scene the hand strays centimetres and the expert brings it back."""

import json

import numpy as np
import pytest

from cofact_lab import libero_dataset as ld
from cofact_lab import libero_merge as lm
from conftest import write_libero_recording

EXPERT = np.array([0.4, -0.3, 0.1, 0.0, 0.0, 0.0, 1.0])


def runs_of_pushes(outputs: list[np.ndarray]) -> list[int]:
    """Lengths of the runs of consecutive steps whose position delta is one push (not the expert's)."""
    runs, last = [], None
    for out in outputs:
        pushed = not np.allclose(out[:3], EXPERT[:3])
        key = tuple(np.round(out[:3], 12)) if pushed else None
        if pushed and key == last:
            runs[-1] += 1
        elif pushed:
            runs.append(1)
        last = key
    return runs


def test_pushes_are_seeded_bounded_and_leave_the_gripper_and_rotation():
    outputs = [ld.PushedExecution(0.1, 5) for _ in range(2)]
    steps = [[execute(EXPERT, "carry") for _ in range(400)] for execute in outputs]
    np.testing.assert_array_equal(np.array(steps[0]), np.array(steps[1]))
    pushed = [o for o in steps[0] if not np.allclose(o[:3], EXPERT[:3])]
    assert pushed, "a rate of 0.1 over 400 steps pushes"
    for o in pushed:
        assert ld.PUSH_SPEED[0] - 1e-9 <= np.linalg.norm(o[:3]) <= ld.PUSH_SPEED[1] + 1e-9
        np.testing.assert_array_equal(o[3:], EXPERT[3:])
    runs = runs_of_pushes(steps[0])
    assert len(runs) == outputs[0].pushes and all(ld.PUSH_STEPS[0] <= n <= ld.PUSH_STEPS[1] for n in runs)
    began = [i for i, o in enumerate(steps[0]) if not np.allclose(o[:3], EXPERT[:3])
             and (i == 0 or not np.allclose(o[:3], steps[0][i - 1][:3]))]
    assert outputs[0].starts == began  # the step each push began at, as the recording logs it (push_frames)
    vertical = np.mean([abs(o[2]) / np.linalg.norm(o[:3]) for o in pushed])
    assert vertical < 0.4  # mostly sideways: a uniform direction's mean is 0.5
    np.testing.assert_array_equal(ld.PushedExecution(0.0, 5)(EXPERT, "carry"), EXPERT)


def test_no_push_while_grasping_or_opening_and_a_push_ends_with_the_travel():
    execute = ld.PushedExecution(1.0, 3)  # every travel step starts or continues a push
    assert not np.allclose(execute(EXPERT, "hover")[:3], EXPERT[:3])
    for phase in ("descend", "close", "lift", "release", "open", "retreat", "failed"):
        np.testing.assert_array_equal(execute(EXPERT, phase), EXPERT)
    assert execute.left == 0  # the push that was under way ended with the travel
    first = execute.pushes
    execute(EXPERT, "lower")
    assert execute.pushes == first + 1  # back in a travel phase, a new push (rate 1), not the old one resumed


def test_the_recording_names_its_pushes_and_refuses_a_resume_with_others(tmp_path):
    import argparse

    def args(pushes):
        return argparse.Namespace(size=96, noise=0.1, seed=7, videos=False, pushes=pushes)

    assert "pushes" not in ld.settings(args(0.0))  # a recording made before pushes existed resumes as it was
    assert ld.settings(args(0.03))["pushes"] == {"rate": 0.03, "steps": list(ld.PUSH_STEPS),
                                                 "speed": list(ld.PUSH_SPEED)}
    root = tmp_path / "rec"
    root.mkdir()
    (root / "cofact_libero.json").write_text(json.dumps(ld.settings(args(0.03))))
    ld.check_settings(root, args(0.03))
    with pytest.raises(ValueError, match="pushes differ"):
        ld.check_settings(root, args(0.0))
    for bad in ("2", "-0.1"):
        with pytest.raises(SystemExit) as exc:
            ld.main(["--out", str(tmp_path / "new"), "--pushes", bad])
        assert f"--pushes {float(bad)}: a probability a step" in str(exc.value) and "\n" not in str(exc.value)
    assert not (tmp_path / "new").exists()


def test_a_pushed_recording_merges_with_an_unpushed_one_and_the_merge_names_both(tmp_path):
    own = write_libero_recording(tmp_path / "own", [(0, 20, 4)], size=16, seed=0).parent
    pushes = {"rate": 0.03, "steps": list(ld.PUSH_STEPS), "speed": list(ld.PUSH_SPEED)}
    settings = {**json.loads((own / "cofact_libero.json").read_text()), "seed": 8, "pushes": pushes}
    pushed = write_libero_recording(tmp_path / "pushed", [(0, 20, 3)], size=16, seed=1, settings=settings).parent
    out = lm.merge(tmp_path / "both", [own, pushed])
    assert (out["episodes"], out["frames"]) == (2, 7)
    merged = json.loads((tmp_path / "both" / "cofact_libero.json").read_text())
    assert merged["seed"] == [7, 8] and merged["pushes"] == [None, pushes] and "takeover" not in merged


@pytest.mark.libero
@pytest.mark.timeout(1800)  # two expert episodes in a real scene, cameras at 64 px
def test_in_a_real_scene_pushes_carry_the_hand_centimetres_off_and_the_expert_brings_it_back():
    from cofact_lab import libero_expert as ex
    from cofact_sim import libero_conventions as le

    le.seed_globally()
    task = le.load_suite("object")[0]  # prepares LIBERO (headless, its patches) before its scenes are imported
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(bddl_file_name=str(task.bddl_file), camera_heights=64, camera_widths=64)

    def path(execute):
        env.seed(le.DEFAULT_SEED)
        hand, labels = [], []
        result = ex.run_episode(env, task, 20, on_step=lambda obs, a: (hand.append(obs["robot0_eef_pos"].copy()),
                                                                       labels.append(a)), execute=execute)
        return result, np.array(hand), labels

    try:
        plain, plain_hand, _ = path(None)
        pushes = ld.PushedExecution(0.05, 11)
        executed = []

        def pushed_execute(action, phase):
            executed.append(pushes(action, phase))
            return executed[-1]

        pushed, pushed_hand, labels = path(pushed_execute)
    finally:
        env.close()
    assert plain.success and pushed.success and pushes.pushes >= 1
    # how far the pushed hand strays from anywhere on the expert's own path
    stray = np.min(np.linalg.norm(pushed_hand[:, None] - plain_hand[None], axis=-1), axis=1)
    assert stray.max() > 0.03, f"the pushes carried the hand at most {stray.max():.3f} m off the path"
    replaced = [i for i, (a, e) in enumerate(zip(labels, executed)) if not np.allclose(a, e)]
    assert replaced and all(np.linalg.norm(executed[i][:3]) <= ld.PUSH_SPEED[1] + 1e-9 for i in replaced)
