"""The confounder benchmark's driver (bench/bench_confounders.py on cofact_lab): what a cell needs next, read from
its folders alone; and its stage-2 start on an abrupt binding: where stage 1 jumps past the start's probe level
between two saves, the driver resumes stage 1 between them with finer saves and fine-tunes from the nearest. The
trainings are real processes of a stand-in trainer that assembles the saves a plan gives."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cofact_lab import confounder_cells as cc
from cofact_lab.confounder_cells import Cell, Protocol
from cofact_lab.confounder_driver import CellDriver, Settings
from cofact_lab.training_processes import TRAINER, Trainings

PROTOCOL = Protocol(arms=("plain",), init_probe=0.325, until_probe=0.8, refine_within=0.1, model_step=200)


def settings(**overrides) -> Settings:
    return Settings(**{"protocol": PROTOCOL, "threads": 1, "train_episodes": 12, "refine_saves": 10, **overrides})


def saved_run(run: Path, probes: dict[int, float], checkpoints: tuple[int, ...] = (), done: bool = True) -> None:
    """A training run folder as cofact-train-reach leaves it: probe.json, saves/STEP, lerobot's checkpoints."""
    for step in probes:
        (run / "saves" / str(step)).mkdir(parents=True, exist_ok=True)
        (run / "saves" / str(step) / "cofact_world.json").write_text("{}")
    (run / "probe.json").write_text(json.dumps({str(k): {"swap_changes_pick": v} for k, v in probes.items()}))
    for step in checkpoints:
        (run / "train" / "checkpoints" / f"{step:06d}").mkdir(parents=True)
    if done:
        (run / ".done").write_text("finished\n")


# cofact-train-reach as the driver sees it: appends its argv to calls.jsonl; a refinement (--resume-from) assembles
# the plan's refined saves and exits, stage 1 (--until-probe) the plan's stage-1 saves, and a fine-tune its model
# (the --save-every save) and then goes on until the driver stops it; --linger: a training that only runs
STAND_IN = textwrap.dedent("""\
    import json, sys, time
    from pathlib import Path
    argv = sys.argv[1:]
    plan = json.loads(Path(__file__).with_name("plan.json").read_text())
    with open(Path(__file__).with_name("calls.jsonl"), "a") as f:
        f.write(json.dumps(argv) + "\\n")
    out = Path(argv[argv.index("--out") + 1])
    if "--linger" in argv:
        time.sleep(120)
    kind = "refine" if "--resume-from" in argv else "stage1" if "--until-probe" in argv else "finetune"
    probes = plan[kind] if kind != "finetune" else {argv[argv.index("--save-every") + 1]: 0.5}
    for step, value in probes.items():
        (out / "saves" / step).mkdir(parents=True, exist_ok=True)
        (out / "saves" / step / "cofact_world.json").write_text("{}")
    (out / "probe.json").write_text(json.dumps({s: {"swap_changes_pick": v} for s, v in probes.items()}))
    if kind == "finetune":
        time.sleep(120)
""")


class StandIn:
    def __init__(self, folder: Path, refine: dict[int, float] | None = None, stage1: dict[int, float] | None = None):
        self.script = folder / TRAINER
        folder.mkdir(parents=True, exist_ok=True)
        self.script.write_text(STAND_IN)
        plan = {"refine": refine or {}, "stage1": stage1 or {100: 0.1}}
        (folder / "plan.json").write_text(json.dumps({k: {str(s): p for s, p in v.items()} for k, v in plan.items()}))

    def calls(self) -> list[tuple[str, list[str]]]:
        f = self.script.with_name("calls.jsonl")
        lines = f.read_text().splitlines() if f.is_file() else []
        return [(Path(a[a.index("--out") + 1]).name, a) for a in map(json.loads, lines)]

    def clear(self) -> None:
        self.script.with_name("calls.jsonl").unlink(missing_ok=True)


def driver(cell: Cell, trainer: StandIn, **overrides) -> CellDriver:
    trainings = Trainings(cell.root, limit=1, command=[sys.executable, str(trainer.script)], poll_s=0.05,
                          log=lambda m: None)
    return CellDriver(cell, settings(**overrides), trainings)


def flag(flags: list[str], name: str) -> str:
    return flags[flags.index(name) + 1]


# ------------------------------------------------------------------ state, from the folders alone
def test_what_a_cell_needs_next_follows_from_its_folders(tmp_path):
    cell = Cell(tmp_path, "size", 0)
    p = PROTOCOL
    assert cc.next_stage(cell, p) == "stage1" and cc.state_line(cell, p) == "stage 1 not bound"
    saved_run(cell.dir / "stage1", {200: 0.3, 400: 0.6})  # ended below the bar: still stage 1
    assert cc.next_stage(cell, p) == "stage1" and cc.bound(cell, p) is None and cc.init_save(cell, p) is None
    saved_run(cell.dir / "stage1_cont1", {200: 0.85})  # its continuation binds at global step 400 + 200
    assert cc.bound(cell, p)["step"] == 600 and cc.init_save(cell, p)["step"] == 200
    assert cc.next_stage(cell, p) == "stage2" and cc.state_line(cell, p) == "control bound at step 600"
    saved_run(cell.dir / "ft_plain", {100: 0.5, 200: 0.5})
    assert cc.model(cell, "plain", p) == cell.dir / "ft_plain" / "saves" / "200"
    assert cc.next_stage(cell, p) == "eval" and cc.state_line(cell, p) == "stage 2 done"
    table = {i: {s: {"episodes": p.episodes} for s in cc.EVAL_SPLITS} for i in p.interventions}
    (cell.dir / "eval" / "plain").mkdir(parents=True)
    (cell.dir / "eval" / "plain" / "results.json").write_text(json.dumps({"table": table}))
    assert cc.next_stage(cell, p) == "diag" and cc.state_line(cell, p) == "evaluated"
    table["ccr"]["aligned"]["episodes"] = 3  # one cell short of --episodes: not evaluated
    (cell.dir / "eval" / "plain" / "results.json").write_text(json.dumps({"table": table}))
    assert cc.next_stage(cell, p) == "eval"
    table["ccr"]["aligned"]["episodes"] = p.episodes
    (cell.dir / "eval" / "plain" / "results.json").write_text(json.dumps({"table": table}))
    cc.diagnosis_dir(cell).mkdir(parents=True)
    (cc.diagnosis_dir(cell) / "diagnosis.json").write_text(json.dumps({"plain": {"episodes": p.episodes}}))
    assert cc.diagnosis_dir(cell) == tmp_path / "diag" / "size_s0"
    assert cc.next_stage(cell, p) is None and cc.state_line(cell, p) == "evaluated and diagnosed"
    # the cofact arm, when the protocol has it, is not there yet
    assert cc.next_stage(cell, Protocol(arms=("plain", "cofact"), until_probe=0.8, model_step=200)) == "stage2"


def test_a_save_counts_only_once_assembled_and_a_run_is_finished_by_its_marker(tmp_path):
    run = tmp_path / "run"
    saved_run(run, {100: 0.1, 200: 0.2}, done=False)
    (run / "saves" / "200" / "cofact_world.json").unlink()  # listed by probe.json, still being written
    assert list(cc.probes(run)) == [100] and not cc.finished(run)
    (run / "loss.json").write_text("{}")
    assert cc.finished(run)


def test_a_cell_is_confounder_colon_seed():
    assert cc.parse_cell(Path("r"), "size:3") == Cell(Path("r"), "size", 3)
    for bad in ("size", "size:x", ":1", "size:-1"):
        with pytest.raises(ValueError, match="CONFOUNDER:SEED"):
            cc.parse_cell(Path("r"), bad)


def test_the_command_line_refuses_a_bad_cell_in_one_line():
    out = subprocess.run([sys.executable, str(Path(__file__).resolve().parents[1] / "bench" / "bench_confounders.py"),
                          "--cells", "size"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "'size': a cell is CONFOUNDER:SEED, e.g. size:0" in out.stderr.strip().splitlines()[-1]


# ------------------------------------------------------------------ the stages, on real training processes
def test_a_jump_past_the_start_level_is_refined_from_lerobots_checkpoint_below_it(tmp_path):
    cell = Cell(tmp_path / "root", "size", 5)
    # stage 1 ended unbound at its step 200; its continuation jumps from 2% to 70% between its steps 100 and 200
    saved_run(cell.dir / "stage1", {100: 0.0, 200: 0.01})
    saved_run(cell.dir / "stage1_cont1", {100: 0.02, 200: 0.7, 300: 0.9}, checkpoints=(100, 200, 300))
    refined = {110: 0.03, 120: 0.05, 130: 0.12, 140: 0.28, 150: 0.35, 160: 0.5, 170: 0.6, 180: 0.62, 190: 0.66,
               200: 0.71}
    trainer = StandIn(tmp_path / "bin", refine=refined)
    d = driver(cell, trainer, ft_save_every=200)
    assert cc.bound(cell, PROTOCOL)["step"] == 500 and cc.init_save(cell, PROTOCOL)["step"] == 300  # 30 points off
    assert d.stage2() == "ran"
    (name, flags), (ft_name, ft_flags) = trainer.calls()
    assert name == "refine_stage1_cont1_100"
    at = {f: flag(flags, f) for f in ("--resume-from", "--save-every", "--stop-at", "--confounder-rate")}
    assert at == {"--resume-from": str(cell.dir / "stage1_cont1" / "train" / "checkpoints" / "000100"),
                  "--save-every": "10", "--stop-at": "200", "--confounder-rate": "0.0"}
    assert (cell.dir / name / ".done").read_text() == "finished\n"
    # the fine-tune starts from the refined save nearest 32.5% (35% at the continuation's step 150: global 350),
    # and is stopped once its model save is assembled
    assert ft_name == "ft_plain"
    assert flag(ft_flags, "--init-from") == str(cell.dir / name / "saves" / "150")
    assert flag(ft_flags, "--confounder-rate") == "0.9" and "--no-cofact" in ft_flags
    assert (cell.dir / "ft_plain" / ".done").read_text() == "stopped after the step-200 save\n"
    record = json.loads((cell.dir / "cell.json").read_text())
    assert record["init"]["step"] == 350 and record["init"]["segment"] == name
    assert [s["step"] for s in record["refined_saves"]] == list(range(310, 410, 10))
    assert record["control"]["step"] == 500  # the control is stage 1's own bound save, not a refined one
    assert record["stage2"]["plain"]["model"] == str(cell.dir / "ft_plain" / "saves" / "200")
    # done once: the driver does not resume it again
    trainer.clear()
    (cell.dir / "ft_plain").rename(cell.dir / "ft_plain.first")
    assert d.stage2() == "ran" and [c[0] for c in trainer.calls()] == ["ft_plain"]
    assert d.stage2() == "done"


def test_no_refinement_where_a_save_is_near_the_level_or_the_probe_never_straddles_it(tmp_path):
    trainer = StandIn(tmp_path / "bin")
    near = Cell(tmp_path / "root", "place", 0)
    saved_run(near.dir / "stage1", {100: 0.0, 200: 0.24, 300: 0.9}, checkpoints=(100, 200, 300))
    assert cc.refine_bracket(near, PROTOCOL) is None  # 24% is within 10 points of 32.5%
    assert driver(near, trainer, ft_save_every=200).stage2() == "ran"
    assert [c[0] for c in trainer.calls()] == ["ft_plain"]
    assert flag(trainer.calls()[0][1], "--init-from") == str(near.dir / "stage1" / "saves" / "200")
    wide = Cell(tmp_path / "root", "brightness", 0)
    saved_run(wide.dir / "stage1", {100: 0.0, 200: 0.9})  # lerobot's checkpoints were not kept
    narrow = Settings(protocol=Protocol(arms=("plain",), refine_within=0.01, model_step=200))
    assert cc.refine_bracket(wide, narrow.protocol) is not None
    d = CellDriver(wide, narrow, driver(wide, trainer).trainings)
    assert d.refine() == "done" and not list(wide.dir.glob("refine_*"))


def test_a_run_another_process_is_training_is_waited_for_not_continued(tmp_path):
    """A driver stopped while its training goes on (in its own session): the next driver waits for that run."""
    cell = Cell(tmp_path / "root", "place", 1)
    saved_run(cell.dir / "stage1", {100: 0.0}, done=False)
    trainer = StandIn(tmp_path / "bin", stage1={100: 0.85})
    d = driver(cell, trainer, max_continuations=3, save_every=100, stage1_steps=3000, continue_steps=1000)
    still = subprocess.Popen([sys.executable, str(trainer.script), "--out", str(cell.dir / "stage1"), "--linger"],
                             start_new_session=True)
    try:
        while not trainer.calls():  # the other driver's training has started
            time.sleep(0.05)
        trainer.clear()
        assert d.stage1() == "waiting" and trainer.calls() == [] and not (cell.dir / "stage1_cont1").exists()
    finally:
        os.killpg(still.pid, 9)
        still.wait()
    assert d.stage1() == "ran" and [c[0] for c in trainer.calls()] == ["stage1_cont1"]
    assert flag(trainer.calls()[0][1], "--init-from") == str(cell.dir / "stage1" / "saves" / "100")
    assert cc.bound(cell, PROTOCOL)["step"] == 200 and d.stage1() == "done"
