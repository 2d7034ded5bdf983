"""The vision-override benchmark's whole protocol for each confounder x training seed, resumable at every stage.

A cell is one confounder and one training seed, in ROOT/<confounder>_s<seed>/:

  stage1/, stage1_cont1/, ...  the control (plain loss, confounder rate 0, 2 colours), probed at every save and stopped
                               once the word-swap probe reaches --until-probe; a run that ends (or was stopped) before
                               that is continued from its last save (--init-from) in the next folder, so the binding
                               step is found by the probe, not by a step budget
  refine_<segment>_<step>/     where no save is within --refine-within of --init-probe (the probe jumps past it between
                               two saves), stage 1 resumed from the save below the jump (lerobot's optimizer, schedule
                               and data order) with --refine-saves saves up to the one above it
  ft_plain/, ft_cofact/        both confounded fine-tunes (plain loss, CofactVLA's CCR + language dropout) from the
                               control's save (or refined save) whose probe is nearest --init-probe; each model is the
                               step --model-step save of a --ft-steps fine-tune (the run stops once that save exists)
  eval/                        bench_reach.py on both models against the bound control: the interventions on paired
                               conflict and aligned episodes (evaluation seed 7)
  ROOT/diag/<cell>/            reach_diagnosis.py on both models: what OPG has to work with on the conflict episodes
  cell.json                    what each stage found (written as it goes)

A folder is finished when it holds `.done` or `loss.json` (cofact-train-reach writes it last); one whose
cofact-train-reach is still running (another process) is waited for; one stopped halfway keeps its saves.
Several drivers may share a ROOT: each stage of a cell is taken under a lock, so one instance may run only
the training stages and another only the evaluations (--stages), one heavy process each; a driver starts a training
only while fewer than --trainings (default 1) run under ROOT.

    python bench/bench_confounders.py --root runs/confounders --cells brightness:0 place:0 size:0 \\
        brightness:1 place:1 size:1 --episodes 200
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.confounder_cells import (  # noqa: E402
    ARMS,
    EVAL_INTERVENTIONS,
    FT_LR,
    FT_RATE,
    FT_STEPS,
    INIT_PROBE,
    MODEL_STEP,
    STAGES,
    UNTIL_PROBE,
    Protocol,
    parse_cell,
)
from cofact_lab.confounder_driver import CellDriver, Settings, drive, log  # noqa: E402
from cofact_lab.training_processes import Trainings  # noqa: E402


def cell_text(text: str) -> str:
    """argparse's check of a CONFOUNDER:SEED (the cell itself needs --root)."""
    try:
        parse_cell(Path("."), text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("runs/confounders"))
    p.add_argument("--cells", nargs="+", type=cell_text, default=[
        "brightness:0", "place:0", "size:0", "brightness:1", "place:1", "size:1"], help="CONFOUNDER:SEED ...")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES),
                   help="the stages this driver runs (another driver may run the rest on the same root)")
    p.add_argument("--episodes", type=int, default=200, help="episodes per evaluation cell")
    p.add_argument("--workers", type=int, default=32)
    p.add_argument("--interventions", nargs="+", default=list(EVAL_INTERVENTIONS))
    p.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS),
                   help="the fine-tunes to train and evaluate")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--trainings", type=int, default=1,
                   help="training runs that may run at once under ROOT (one driver runs one; start more drivers)")
    p.add_argument("--ready-timeout", type=float, default=900, help="seconds an evaluation server may take to start")
    p.add_argument("--train-episodes", type=int, default=1500, help="demonstrations of each training run")
    p.add_argument("--probe-scenes", type=int, default=50, help="the evaluation's word-swap probe (x 4 noise seeds)")
    p.add_argument("--stage1-steps", type=int, default=3000)
    p.add_argument("--continue-steps", type=int, default=1000, help="length of each continuation of stage 1")
    p.add_argument("--max-continuations", type=int, default=3)
    p.add_argument("--save-every", type=int, default=200, help="stage 1's save (and probe) interval")
    p.add_argument("--until-probe", type=float, default=UNTIL_PROBE)
    p.add_argument("--init-probe", type=float, default=INIT_PROBE)
    p.add_argument("--refine-within", type=float, default=0.1,
                   help="refine stage 1 between two saves when no save's probe is this close to --init-probe")
    p.add_argument("--refine-saves", type=int, default=10, help="saves of a refinement between those two saves")
    p.add_argument("--ft-steps", type=int, default=FT_STEPS)
    p.add_argument("--ft-save-every", type=int, default=100)
    p.add_argument("--ft-rate", type=float, default=FT_RATE)
    p.add_argument("--ft-lr", type=float, default=FT_LR)
    p.add_argument("--model-step", type=int, default=MODEL_STEP, help="the fine-tunes' save that is the model")
    p.add_argument("--poll-s", type=float, default=30.0, help="how often a waiting driver looks again")
    p.add_argument("--once", action="store_true", help="do what can be done now and exit instead of waiting")
    args = p.parse_args(argv)
    protocol = Protocol(until_probe=args.until_probe, init_probe=args.init_probe, refine_within=args.refine_within,
                        model_step=args.model_step, arms=tuple(args.arms), episodes=args.episodes,
                        interventions=tuple(args.interventions))
    settings = Settings(protocol=protocol, threads=args.threads, train_episodes=args.train_episodes,
                        stage1_steps=args.stage1_steps, continue_steps=args.continue_steps,
                        max_continuations=args.max_continuations, save_every=args.save_every,
                        refine_saves=args.refine_saves, ft_steps=args.ft_steps, ft_save_every=args.ft_save_every,
                        ft_rate=args.ft_rate, ft_lr=args.ft_lr, workers=args.workers,
                        ready_timeout=args.ready_timeout, probe_scenes=args.probe_scenes)
    trainings = Trainings(args.root, limit=args.trainings, log=log)
    drivers = [CellDriver(parse_cell(args.root, c), settings, trainings) for c in args.cells]
    drive(drivers, tuple(args.stages), once=args.once, poll_s=args.poll_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
