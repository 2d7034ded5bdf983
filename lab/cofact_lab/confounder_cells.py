"""What a confounder x training-seed cell of the vision-override benchmark has done, read from its folders alone.

A cell is one confounder and one training seed, in ROOT/<confounder>_s<seed>/ (docs/benchmark.md):

  stage1/, stage1_cont1/, ...  the control (plain loss, confounder rate 0), continued from its last save until the
                               word-swap probe reaches the bar
  refine_<segment>_<step>/     stage 1 resumed between two saves whose probes straddle the fine-tunes' start level
  ft_plain/, ft_cofact/        both confounded fine-tunes, from the save whose probe is nearest that level
  eval/, ROOT/diag/<cell>/     the evaluation and the diagnosis of both models
  cell.json                    what each stage found

Every function here only reads files: which stage a cell needs next follows from what is on disk.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

STAGES = ("stage1", "stage2", "eval", "diag")
# The benchmark's protocol (docs/benchmark.md): the control stops at probe 0.8; both fine-tunes start from the control
# run's save at probe 32.5% (its step 1000), rate 0.9, lr 5e-4 over 600 steps, and the models are the step-200 saves.
UNTIL_PROBE, INIT_PROBE = 0.8, 0.325
FT_STEPS, MODEL_STEP, FT_RATE, FT_LR = 600, 200, 0.9, 5e-4
EVAL_INTERVENTIONS = ("none", "cfg", "opg", "opg+ccr", "ccr")
EVAL_SPLITS = ("conflict", "aligned")
ARMS = {"plain": ("ft_plain", ["--no-cofact"]), "cofact": ("ft_cofact", [])}


@dataclass(frozen=True)
class Protocol:
    """The settings that decide what a cell's folders mean: when the control is bound, where stage 2 starts,
    which save is the model and how many episodes make an evaluation complete."""
    until_probe: float = UNTIL_PROBE
    init_probe: float = INIT_PROBE
    refine_within: float = 0.1
    model_step: int = MODEL_STEP
    arms: tuple[str, ...] = tuple(ARMS)
    episodes: int = 200
    interventions: tuple[str, ...] = EVAL_INTERVENTIONS


@dataclass(frozen=True)
class Cell:
    root: Path
    confounder: str
    seed: int

    @property
    def dir(self) -> Path:
        return self.root / f"{self.confounder}_s{self.seed}"

    @property
    def name(self) -> str:
        return f"{self.confounder} seed {self.seed}"


def parse_cell(root: Path, text: str) -> Cell:
    """CONFOUNDER:SEED, e.g. size:0; a ValueError says what is wrong."""
    conf, _, seed = text.partition(":")
    if not conf or not seed.isdigit():
        raise ValueError(f"{text!r}: a cell is CONFOUNDER:SEED, e.g. size:0")
    return Cell(root, conf, int(seed))


def finished(run: Path) -> bool:
    """A training folder is finished when it holds `.done` or `loss.json` (cofact-train-reach writes it last)."""
    return (run / ".done").is_file() or (run / "loss.json").is_file()


def probes(run: Path) -> dict[int, dict]:
    """step -> probe of every save cofact-train-reach has assembled (saves/STEP exists) in a run folder."""
    f = run / "probe.json"
    found = json.loads(f.read_text()) if f.is_file() else {}
    return {int(s): p for s, p in found.items() if (run / "saves" / s / "cofact_world.json").is_file()}


def segments(cell: Cell) -> list[Path]:
    """Stage 1's folders in training order: stage1, then each continuation that exists."""
    segs = [cell.dir / "stage1"]
    while (cell.dir / f"stage1_cont{len(segs)}").exists():
        segs.append(cell.dir / f"stage1_cont{len(segs)}")
    return segs


def segment_offsets(cell: Cell) -> dict[str, int]:
    """Each stage-1 segment's first global step: a continuation counts on from its predecessor's last save."""
    offsets, offset = {}, 0
    for seg in segments(cell):
        offsets[seg.name] = offset
        offset += max(probes(seg), default=0)
    return offsets


def stage1_saves(cell: Cell) -> list[dict]:
    """Every stage-1 save in training order: global step, probe, path (continuations counted on)."""
    out = []
    for seg, offset in zip(segments(cell), segment_offsets(cell).values()):
        out += [{"step": offset + s, "segment": seg.name, "path": str(seg / "saves" / str(s)), "probe": p}
                for s, p in sorted(probes(seg).items())]
    return out


def refined_saves(cell: Cell) -> list[dict]:
    """The saves of stage 1's refinements, in global steps (the folder names the segment it resumed)."""
    offsets, out = segment_offsets(cell), []
    for run in sorted(cell.dir.glob("refine_*")):
        seg = run.name.removeprefix("refine_").rsplit("_", 1)[0]
        out += [{"step": offsets.get(seg, 0) + s, "segment": run.name, "path": str(run / "saves" / str(s)),
                 "probe": p} for s, p in sorted(probes(run).items())]
    return out


def _swap(save: dict) -> float:
    return save["probe"]["swap_changes_pick"]


def bound(cell: Cell, protocol: Protocol) -> dict | None:
    """The first stage-1 save whose probe reaches the bar (the control), or None."""
    return next((s for s in stage1_saves(cell) if _swap(s) >= protocol.until_probe), None)


def _saves_up_to_bound(cell: Cell, protocol: Protocol) -> list[dict] | None:
    b = bound(cell, protocol)
    if b is None:
        return None
    return [s for s in stage1_saves(cell) + refined_saves(cell) if s["step"] <= b["step"]]


def refine_bracket(cell: Cell, protocol: Protocol) -> tuple[dict, dict] | None:
    """Two successive saves of one stage-1 segment, up to the bound one, whose probes straddle --init-probe
    while no save is within --refine-within of it: stage 1 jumped past the level between them."""
    upto = _saves_up_to_bound(cell, protocol)
    if upto is None:
        return None
    target = protocol.init_probe
    if any(abs(_swap(s) - target) <= protocol.refine_within for s in upto):
        return None
    b = bound(cell, protocol)
    saves = [s for s in stage1_saves(cell) if s["step"] <= b["step"]]
    for lo, hi in zip(saves, saves[1:]):
        if lo["segment"] == hi["segment"] and hi["step"] - lo["step"] > 1 and _swap(lo) < target <= _swap(hi):
            return lo, hi
    return None


def init_save(cell: Cell, protocol: Protocol) -> dict | None:
    """Stage 2's start: the save up to the bound one whose probe is nearest --init-probe (the earliest on ties)."""
    upto = _saves_up_to_bound(cell, protocol)
    if upto is None:
        return None
    return min(upto, key=lambda s: (abs(_swap(s) - protocol.init_probe), s["step"]))


def model(cell: Cell, arm: str, protocol: Protocol) -> Path:
    """An arm's model: the --model-step save of its fine-tune."""
    return cell.dir / ARMS[arm][0] / "saves" / str(protocol.model_step)


def has_model(cell: Cell, arm: str, protocol: Protocol) -> bool:
    return (model(cell, arm, protocol) / "cofact_world.json").is_file()


def stage2_done(cell: Cell, protocol: Protocol) -> bool:
    return all(has_model(cell, a, protocol) for a in protocol.arms)


def eval_done(cell: Cell, protocol: Protocol) -> bool:
    """Both models' results hold every intervention x split at --episodes."""
    for arm in protocol.arms:
        f = cell.dir / "eval" / arm / "results.json"
        table = json.loads(f.read_text()).get("table", {}) if f.is_file() else {}
        if any(table.get(i, {}).get(s, {}).get("episodes") != protocol.episodes
               for i in protocol.interventions for s in EVAL_SPLITS):
            return False
    return True


def diagnosis_dir(cell: Cell) -> Path:
    return cell.root / "diag" / cell.dir.name


def diagnosed(cell: Cell) -> dict:
    f = diagnosis_dir(cell) / "diagnosis.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def arm_diagnosed(cell: Cell, arm: str, protocol: Protocol) -> bool:
    return diagnosed(cell).get(arm, {}).get("episodes") == protocol.episodes


def diag_done(cell: Cell, protocol: Protocol) -> bool:
    return all(arm_diagnosed(cell, a, protocol) for a in protocol.arms)


def stage_done(cell: Cell, stage: str, protocol: Protocol) -> bool:
    """Whether one of STAGES is complete for a cell."""
    checks = {"stage1": lambda: bound(cell, protocol) is not None, "stage2": lambda: stage2_done(cell, protocol),
              "eval": lambda: eval_done(cell, protocol), "diag": lambda: diag_done(cell, protocol)}
    return checks[stage]()


def next_stage(cell: Cell, protocol: Protocol) -> str | None:
    """The first of STAGES the cell still needs (the evaluation and the diagnosis both follow stage 2), or None."""
    return next((s for s in STAGES if not stage_done(cell, s, protocol)), None)


def state_line(cell: Cell, protocol: Protocol) -> str:
    """How far a cell has come, in a few words."""
    b = bound(cell, protocol)
    return ("evaluated and diagnosed" if eval_done(cell, protocol) and diag_done(cell, protocol) else
            "evaluated" if eval_done(cell, protocol) else "stage 2 done" if stage2_done(cell, protocol) else
            f"control bound at step {b['step']}" if b else "stage 1 not bound")


def summary(cell: Cell, protocol: Protocol) -> dict:
    """cell.json: every save, the control, stage 2's start and both fine-tunes' probes and models."""
    s = {"confounder": cell.confounder, "seed": cell.seed, "stage1_saves": stage1_saves(cell),
         "refined_saves": refined_saves(cell), "control": bound(cell, protocol), "init": init_save(cell, protocol),
         "stage2": {}}
    for arm, (folder, _) in ARMS.items():
        s["stage2"][arm] = {"probes": {str(k): v for k, v in probes(cell.dir / folder).items()},
                            "model": str(model(cell, arm, protocol)) if has_model(cell, arm, protocol) else None}
    return s
