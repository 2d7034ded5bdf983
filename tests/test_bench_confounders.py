"""bench/bench_confounders.py's stage-2 start on an abrupt binding: where stage 1 jumps past the start's probe level
between two saves, the driver resumes stage 1 between them with finer saves and fine-tunes from the nearest."""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_confounders  # noqa: E402


def args(**overrides) -> argparse.Namespace:
    base = dict(arms=["plain"], trainings=1, init_probe=0.325, until_probe=0.8, refine_within=0.1, refine_saves=10,
                threads=1, train_episodes=12, ft_rate=0.9, ft_steps=600, ft_lr=5e-4, ft_save_every=100,
                model_step=200)
    return argparse.Namespace(**{**base, **overrides})


def saved_run(run: Path, probes: dict[int, float], checkpoints: tuple[int, ...] = ()) -> None:
    """A training run folder as cofact-train-reach leaves it: probe.json, saves/STEP, lerobot's checkpoints."""
    for step in probes:
        (run / "saves" / str(step)).mkdir(parents=True)
        (run / "saves" / str(step) / "cofact_world.json").write_text("{}")
    (run / "probe.json").write_text(json.dumps({str(k): {"swap_changes_pick": v} for k, v in probes.items()}))
    for step in checkpoints:
        (run / "train" / "checkpoints" / f"{step:06d}").mkdir(parents=True)
    (run / ".done").write_text("finished\n")


def fake_training(calls: list, refined: dict[int, float]):
    """cofact-train-reach as the driver sees it: a refinement assembles these saves, a fine-tune its model."""
    def train_reach(run: Path, flags: list[str], stop_at_save: int | None = None) -> int:
        calls.append((run.name, flags))
        if "--resume-from" in flags:
            saved_run(run, refined)
        else:
            saved_run(run, {stop_at_save or 100: 0.5})
        return 0
    return train_reach


def test_a_jump_past_the_start_level_is_refined_from_lerobots_checkpoint_below_it(tmp_path, monkeypatch):
    cell = bench_confounders.Cell(tmp_path, "size", 5, args())
    # stage 1 ended unbound at its step 200; its continuation jumps from 2% to 70% between its steps 100 and 200
    saved_run(cell.dir / "stage1", {100: 0.0, 200: 0.01})
    saved_run(cell.dir / "stage1_cont1", {100: 0.02, 200: 0.7, 300: 0.9}, checkpoints=(100, 200, 300))
    calls = []
    refined = {110: 0.03, 120: 0.05, 130: 0.12, 140: 0.28, 150: 0.35, 160: 0.5, 170: 0.6, 180: 0.62, 190: 0.66,
               200: 0.71}
    monkeypatch.setattr(bench_confounders, "train_reach", fake_training(calls, refined))
    monkeypatch.setattr(bench_confounders, "trainings_under", lambda root: 0)
    assert cell.bound()["step"] == 500 and cell.init_save()["step"] == 300  # 2%: 30 points off
    assert cell.stage2() == "ran"
    (name, flags), (ft_name, ft_flags) = calls
    assert name == "refine_stage1_cont1_100"
    at = {f: flags[flags.index(f) + 1] for f in ("--resume-from", "--save-every", "--stop-at", "--confounder-rate")}
    assert at == {"--resume-from": str(cell.dir / "stage1_cont1" / "train" / "checkpoints" / "000100"),
                  "--save-every": "10", "--stop-at": "200", "--confounder-rate": "0.0"}
    # the fine-tune starts from the refined save nearest 32.5% (35% at the continuation's step 150: global 350)
    assert ft_name == "ft_plain"
    assert ft_flags[ft_flags.index("--init-from") + 1] == str(cell.dir / name / "saves" / "150")
    record = json.loads((cell.dir / "cell.json").read_text())
    assert record["init"]["step"] == 350 and record["init"]["segment"] == name
    assert [s["step"] for s in record["refined_saves"]] == list(range(310, 410, 10))
    assert record["control"]["step"] == 500  # the control is stage 1's own bound save, not a refined one
    # done once: the driver does not resume it again
    calls.clear()
    (cell.dir / "ft_plain").rename(cell.dir / "ft_plain.first")
    assert cell.stage2() == "ran" and [c[0] for c in calls] == ["ft_plain"]


def test_no_refinement_where_a_save_is_near_the_level_or_the_probe_never_straddles_it(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(bench_confounders, "train_reach", fake_training(calls, {}))
    monkeypatch.setattr(bench_confounders, "trainings_under", lambda root: 0)
    near = bench_confounders.Cell(tmp_path, "place", 0, args())
    saved_run(near.dir / "stage1", {100: 0.0, 200: 0.24, 300: 0.9}, checkpoints=(100, 200, 300))
    assert near.refine_bracket() is None  # 24% is within 10 points of 32.5%
    assert near.stage2() == "ran" and [c[0] for c in calls] == ["ft_plain"]
    assert calls[0][1][calls[0][1].index("--init-from") + 1] == str(near.dir / "stage1" / "saves" / "200")
    wide = bench_confounders.Cell(tmp_path, "brightness", 0, args(refine_within=0.01))
    saved_run(wide.dir / "stage1", {100: 0.0, 200: 0.9})  # lerobot's checkpoints were not kept
    assert wide.refine_bracket() is not None and wide.refine() == "done"
    assert not list(wide.dir.glob("refine_*"))


def test_a_run_another_process_is_training_is_waited_for_not_continued(tmp_path, monkeypatch):
    """A driver stopped while its training goes on (in its own session): the next driver waits for that run."""
    calls = []
    monkeypatch.setattr(bench_confounders, "train_reach", fake_training(calls, {}))
    monkeypatch.setattr(bench_confounders, "trainings_under", lambda root: 0)
    cell = bench_confounders.Cell(tmp_path, "place", 1, args(max_continuations=3, save_every=100, stage1_steps=3000,
                                                             continue_steps=1000))
    saved_run(cell.dir / "stage1", {100: 0.0})
    (cell.dir / "stage1" / ".done").unlink()
    monkeypatch.setattr(bench_confounders, "training_outs", lambda: [(cell.dir / "stage1").resolve()])
    assert cell.stage1() == "waiting" and calls == [] and not (cell.dir / "stage1_cont1").exists()
    monkeypatch.setattr(bench_confounders, "training_outs", lambda: [])
    assert cell.stage1() == "ran" and [c[0] for c in calls] == ["stage1_cont1"]
