"""The vision-override benchmark's protocol for each confounder x training seed, resumable at every stage
(bench/bench_confounders.py is its command line; cofact_lab.confounder_cells says what each folder holds).

Each stage of a cell is taken under a lock, so several drivers may share a root, one running only the trainings
and another only the evaluations; a training starts only while fewer than `trainings` run under the root, and a
run that another process is still training is waited for."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from cofact_lab import confounder_cells as cc
from cofact_lab.confounder_cells import ARMS, EVAL_SPLITS, Cell, Protocol
from cofact_lab.training_processes import Trainings, locked

STAGE1_LR = "1e-3"


def log(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S', time.gmtime())} {msg}", flush=True)


@dataclass(frozen=True)
class Settings:
    """How the driver trains and evaluates (the protocol decides what the results mean)."""
    protocol: Protocol = field(default_factory=Protocol)
    threads: int = 1
    train_episodes: int = 1500
    stage1_steps: int = 3000
    continue_steps: int = 1000
    max_continuations: int = 3
    save_every: int = 200
    refine_saves: int = 10
    ft_steps: int = cc.FT_STEPS
    ft_save_every: int = 100
    ft_rate: float = cc.FT_RATE
    ft_lr: float = cc.FT_LR
    workers: int = 32
    ready_timeout: float = 900
    probe_scenes: int = 50


def share_dataset(run: Path, siblings: list[Path]) -> None:
    """Hard-links the first sibling run's finished demonstrations into RUN/dataset when RUN has none: runs of one
    world and seed write the same episodes, and cofact-train-reach checks the copy's world, seed and count before
    reusing it (and rewrites it when they differ)."""
    if (run / "dataset").exists():
        return
    for sib in siblings:
        src = sib / "dataset"
        if (src / "cofact_world.json").is_file() and sib.resolve() != run.resolve():
            run.mkdir(parents=True, exist_ok=True)
            shutil.copytree(src, run / "dataset", copy_function=os.link)
            log(f"  dataset: linked from {src}")
            return


def write_summary(cell: Cell, protocol: Protocol) -> None:
    cell.dir.mkdir(parents=True, exist_ok=True)
    (cell.dir / "cell.json").write_text(json.dumps(cc.summary(cell, protocol), indent=1) + "\n")


def _pct(save: dict) -> str:
    return f"{100 * save['probe']['swap_changes_pick']:.1f}%"


class CellDriver:
    """Runs one cell's stages; each returns "done", "ran", "waiting" (a lock, a running training, the training
    limit) or "failed". `evaluate_model` and `diagnose_model` are the evaluation's and diagnosis's command lines
    (cofact_lab.reach_benchmark.main and cofact_lab.reach_diagnosis.main), given an argument list."""

    def __init__(self, cell: Cell, settings: Settings, trainings: Trainings,
                 evaluate_model: Callable[[list[str]], int] | None = None,
                 diagnose_model: Callable[[list[str]], int] | None = None):
        self.cell, self.settings, self.trainings = cell, settings, trainings
        self.protocol = settings.protocol
        self.evaluate_model, self.diagnose_model = evaluate_model, diagnose_model

    def world_flags(self, rate: float) -> list[str]:
        s = self.settings
        return ["--confounder", self.cell.confounder, "--seed", str(self.cell.seed), "--confounder-rate", str(rate),
                "--n-colours", "2", "--threads", str(s.threads), "--episodes", str(s.train_episodes)]

    def stage1(self) -> str:
        """Runs (or continues) the control until its probe reaches the bar."""
        cell, s, p = self.cell, self.settings, self.protocol
        if cc.bound(cell, p) is not None:
            return "done"
        segs = cc.segments(cell)
        last = segs[-1]
        if self.trainings.busy(last):
            return "waiting"
        with locked(cell.dir / "stage1.lock") as mine:
            if not mine:
                return "waiting"
            if last.exists() and (cc.finished(last) or cc.probes(last)):  # ended, or stopped halfway: go on from it
                if len(segs) > s.max_continuations:
                    log(f"{cell.name}: not bound after {len(segs) - 1} continuations; giving up")
                    return "failed"
                last = cell.dir / f"stage1_cont{len(segs)}"
            elif last.exists():  # kept aside: cofact-train-reach empties its train/ folder on start
                aside = last.with_name(f"{last.name}.stopped-{time.strftime('%H%M%S', time.gmtime())}")
                last.rename(aside)
                log(f"{cell.name}: {last.name} was stopped before its first save (kept as {aside.name}); running it "
                    "again")
            before = cc.stage1_saves(cell)
            if last.name == "stage1":
                extra = ["--steps", str(s.stage1_steps)]
            else:
                init = before[-1]
                log(f"{cell.name}: probe {_pct(init)} at step {init['step']} "
                    f"(below {p.until_probe:.0%}): continuing from it in {last.name}")
                extra = ["--init-from", init["path"], "--steps", str(s.continue_steps)]
            log(f"{cell.name}: stage 1 in {last}")
            share_dataset(last, segs)
            rc = self.trainings.train(last, [*self.world_flags(0.0), "--no-cofact", "--lr", STAGE1_LR, *extra,
                                             "--save-every", str(s.save_every), "--until-probe", str(p.until_probe)])
            write_summary(cell, p)
            if rc != 0 and not cc.probes(last):
                log(f"{cell.name}: cofact-train-reach exited {rc} before its first save (see {last}.log)")
                return "failed"
        return "ran"

    def refine(self) -> str:
        """Resumes stage 1 from the save below a jump past --init-probe, with finer saves up to the one above."""
        cell, p = self.cell, self.protocol
        bracket = cc.refine_bracket(cell, p)
        if bracket is None:
            return "done"
        lo, hi = (int(Path(s["path"]).name) for s in bracket)  # the steps within their segment
        seg = cell.dir / bracket[0]["segment"]
        run = cell.dir / f"refine_{seg.name}_{lo}"
        if cc.finished(run):
            return "done"
        if self.trainings.running(run):
            return "waiting"
        checkpoint = seg / "train" / "checkpoints" / f"{lo:06d}"
        if not checkpoint.is_dir():
            log(f"{cell.name}: no lerobot checkpoint {checkpoint} to refine from; stage 2 starts from the nearest save")
            return "done"
        if self.trainings.full():
            return "waiting"
        every = max(1, (hi - lo) // self.settings.refine_saves)
        log(f"{cell.name}: no save within {p.refine_within:.0%} of probe {p.init_probe:.1%} (step "
            f"{bracket[0]['step']}: {_pct(bracket[0])}, step {bracket[1]['step']}: {_pct(bracket[1])}): resuming "
            f"{seg.name} at its step {lo} with a save every {every} steps")
        rc = self.trainings.train(run, [*self.world_flags(0.0), "--no-cofact", "--lr", STAGE1_LR, "--resume-from",
                                        str(checkpoint), "--save-every", str(every), "--stop-at", str(hi)])
        if rc != 0:  # marked done: not retried; stage 2 takes the nearest of whatever saves it assembled
            (run / ".done").write_text(f"exited {rc}\n")
            log(f"{cell.name}: the refinement exited {rc} (see {run}.log); stage 2 starts from the nearest save")
        write_summary(cell, p)
        return "ran"

    def stage2(self) -> str:
        cell, s, p = self.cell, self.settings, self.protocol
        if cc.stage2_done(cell, p):
            return "done"
        if cc.init_save(cell, p) is None:
            return "waiting"
        with locked(cell.dir / "stage2.lock") as mine:
            if not mine:
                return "waiting"
            if self.refine() == "waiting":
                return "waiting"
            init = cc.init_save(cell, p)
            for arm in p.arms:
                folder, flags = ARMS[arm]
                if cc.has_model(cell, arm, p):
                    continue
                run = cell.dir / folder
                if self.trainings.busy(run):
                    return "waiting"
                log(f"{cell.name}: stage 2 {arm} from step {init['step']} (probe {_pct(init)})")
                share_dataset(run, [cell.dir / f for f, _ in ARMS.values()])
                rc = self.trainings.train(
                    run, [*self.world_flags(s.ft_rate), "--init-from", init["path"], "--steps", str(s.ft_steps),
                          "--lr", str(s.ft_lr), "--save-every", str(s.ft_save_every), "--log-freq", "10", *flags],
                    stop_when=lambda run=run: p.model_step in cc.probes(run),
                    stopped_note=f"stopped after the step-{p.model_step} save")
                if rc != 0 and not cc.has_model(cell, arm, p):
                    log(f"{cell.name}: the {arm} fine-tune exited {rc} without its model (see {run}.log)")
                    return "failed"
            write_summary(cell, p)
        return "ran"

    def evaluate(self) -> str:
        cell, s, p = self.cell, self.settings, self.protocol
        if cc.eval_done(cell, p):
            return "done"
        if not cc.stage2_done(cell, p):
            return "waiting"
        evaluate_model = self.evaluate_model
        if evaluate_model is None:
            from cofact_lab.reach_benchmark import main as evaluate_model
        with locked(cell.dir / "eval.lock") as mine:
            if not mine:
                return "waiting"
            control = cc.bound(cell, p)
            for arm in p.arms:
                log(f"{cell.name}: evaluating {arm} ({p.episodes} episodes a cell) against the control "
                    f"at step {control['step']}")
                rc = evaluate_model(["--ckpt", str(cc.model(cell, arm, p)), "--name", arm, "--control",
                                     control["path"], "--out", str(cell.dir / "eval"), "--episodes", str(p.episodes),
                                     "--workers", str(s.workers), "--threads", str(s.threads),
                                     "--ready-timeout", str(s.ready_timeout), "--probe-scenes", str(s.probe_scenes),
                                     "--only", "table", "--skip-instruction-removed", "--allow-uncalibrated",
                                     "--splits", *EVAL_SPLITS, "--interventions", *p.interventions])
                if rc != 0:
                    raise RuntimeError(f"bench_reach.py exited {rc} for {cell.name} {arm}")
        return "ran"

    def diagnose(self) -> str:
        cell, s, p = self.cell, self.settings, self.protocol
        if cc.diag_done(cell, p):
            return "done"
        if not cc.stage2_done(cell, p):
            return "waiting"
        diagnose_model = self.diagnose_model
        if diagnose_model is None:
            from cofact_lab.reach_diagnosis import main as diagnose_model
        with locked(cell.dir / "diag.lock") as mine:
            if not mine:
                return "waiting"
            for arm in p.arms:
                if cc.arm_diagnosed(cell, arm, p):
                    continue
                log(f"{cell.name}: diagnosing {arm} ({p.episodes} conflict episodes)")
                rc = diagnose_model(["--ckpt", str(cc.model(cell, arm, p)), "--name", arm, "--episodes",
                                     str(p.episodes), "--threads", str(s.threads), "--out",
                                     str(cc.diagnosis_dir(cell))])
                if rc != 0:
                    raise RuntimeError(f"reach_diagnosis.py exited {rc} for {cell.name} {arm}")
        return "ran"


# stage 2 and the evaluations of a cell come before later cells' stage 1, so cells finish one by one
ORDER = (("eval", CellDriver.evaluate), ("diag", CellDriver.diagnose), ("stage2", CellDriver.stage2),
         ("stage1", CellDriver.stage1))


def drive(drivers: list[CellDriver], stages: tuple[str, ...] = cc.STAGES, once: bool = False,
          poll_s: float = 30.0) -> None:
    """Runs the first stage that can run, cell by cell in ORDER, until nothing is left to run (or, with once, until
    nothing can run now); waits poll_s between looks while something waits on another driver."""
    while True:
        states = []
        for stage, work in ORDER:
            if stage not in stages:
                continue
            for driver in drivers:
                states.append(work(driver))
                if states[-1] == "ran":
                    break
            if states[-1:] == ["ran"]:
                break
        for driver in drivers:
            if driver.cell.dir.exists():
                write_summary(driver.cell, driver.protocol)
        if "ran" in states:
            continue
        if "waiting" not in states or once:
            break
        time.sleep(poll_s)
    for driver in drivers:
        log(f"{driver.cell.name}: {cc.state_line(driver.cell, driver.protocol)}")
