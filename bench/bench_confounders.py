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
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

STAGES = ("stage1", "stage2", "eval", "diag")
# The benchmark's protocol (docs/benchmark.md): the control stops at probe 0.8; both fine-tunes start from the control
# run's save at probe 32.5% (its step 1000), rate 0.9, lr 5e-4 over 600 steps, and the models are the step-200 saves.
UNTIL_PROBE, INIT_PROBE = 0.8, 0.325
STAGE1_LR = "1e-3"
FT_STEPS, MODEL_STEP, FT_RATE, FT_LR = 600, 200, 0.9, 5e-4
EVAL_INTERVENTIONS = ("none", "cfg", "opg", "opg+ccr", "ccr")
EVAL_SPLITS = ("conflict", "aligned")
ARMS = {"plain": ("ft_plain", ["--no-cofact"]), "cofact": ("ft_cofact", [])}


def log(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S', time.gmtime())} {msg}", flush=True)


def finished(run: Path) -> bool:
    return (run / ".done").is_file() or (run / "loss.json").is_file()


def probes(run: Path) -> dict[int, dict]:
    """step -> probe of every save cofact-train-reach has assembled (saves/STEP exists) in a run folder."""
    f = run / "probe.json"
    found = json.loads(f.read_text()) if f.is_file() else {}
    return {int(s): p for s, p in found.items() if (run / "saves" / s / "cofact_world.json").is_file()}


def training_outs() -> list[Path]:
    """The --out folders of every cofact-train-reach running on this machine (from each process's own argv)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            argv = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
            cwd = Path(os.readlink(proc / "cwd"))
        except OSError:
            continue
        if not any(Path(a).name == "cofact-train-reach" for a in argv[:2]):
            continue
        for i, a in enumerate(argv):
            out = a.split("=", 1)[1] if a.startswith("--out=") else argv[i + 1] if a == "--out" and i + 1 < len(argv) \
                else None
            if out:  # a relative --out is relative to that process's working directory
                found.append((cwd / out).resolve())
    return found


def trainings_under(root: Path) -> int:
    """How many cofact-train-reach processes (ours are waited for, so these are other drivers') write below ROOT."""
    here = root.resolve()
    return sum(here in o.parents for o in training_outs())


def training_now(run: Path) -> bool:
    """Whether a cofact-train-reach (a driver that stopped, or another one) is writing RUN now: it is waited for."""
    return run.resolve() in training_outs()


@contextmanager
def locked(path: Path):
    """An exclusive, non-blocking lock; yields False when another driver holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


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


def keep_niceness(pid: int) -> None:
    """A new session is a new scheduling autogroup on Linux, where the niceness it inherited counts only against its
    own processes: give the group the driver's, so that a niced driver's training stays in the background."""
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    if nice > 0:
        try:
            Path(f"/proc/{pid}/autogroup").write_text(str(nice))
        except OSError:  # no autogroups (another OS, or a kernel without them)
            pass


def train_reach(run: Path, flags: list[str], stop_at_save: int | None = None) -> int:
    """cofact-train-reach --out RUN FLAGS, its console in RUN.log; with stop_at_save, stopped once that save is
    assembled. Returns its exit status (0 when stopped at the save); marks the run done."""
    exe = Path(sys.executable).with_name("cofact-train-reach")
    cmd = [str(exe) if exe.exists() else "cofact-train-reach", "--out", str(run), *flags]
    run.parent.mkdir(parents=True, exist_ok=True)
    log(f"  $ cofact-train-reach --out {run} {' '.join(flags)}")
    with open(run.with_suffix(".log"), "w") as console:
        proc = subprocess.Popen(cmd, stdout=console, stderr=subprocess.STDOUT, start_new_session=True)
        keep_niceness(proc.pid)
        try:
            while proc.poll() is None:
                time.sleep(5)
                if stop_at_save is not None and stop_at_save in probes(run):
                    log(f"  save {stop_at_save} assembled: stopping {run.name}")
                    os.killpg(proc.pid, signal.SIGTERM)
                    proc.wait()
                    (run / ".done").write_text(f"stopped after the step-{stop_at_save} save\n")
                    return 0
        except BaseException:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
    if proc.returncode == 0:
        (run / ".done").write_text("finished\n")
    return proc.returncode


class Cell:
    def __init__(self, root: Path, confounder: str, seed: int, args: argparse.Namespace):
        self.confounder, self.seed, self.args = confounder, seed, args
        self.dir = root / f"{confounder}_s{seed}"
        self.name = f"{confounder} seed {seed}"

    # ------------------------------------------------------------------ state, from the folders alone
    def segments(self) -> list[Path]:
        segs = [self.dir / "stage1"]
        k = 1
        while (self.dir / f"stage1_cont{k}").exists():
            segs.append(self.dir / f"stage1_cont{k}")
            k += 1
        return segs

    def segment_offsets(self) -> dict[str, int]:
        """Each stage-1 segment's first global step: a continuation counts on from its predecessor's last save."""
        offsets, offset = {}, 0
        for seg in self.segments():
            offsets[seg.name] = offset
            offset += max(probes(seg), default=0)
        return offsets

    def stage1_saves(self) -> list[dict]:
        """Every stage-1 save in training order: global step, probe, path (continuations counted on)."""
        out = []
        for seg, offset in zip(self.segments(), self.segment_offsets().values()):
            out += [{"step": offset + s, "segment": seg.name, "path": str(seg / "saves" / str(s)), "probe": p}
                    for s, p in sorted(probes(seg).items())]
        return out

    def refined_saves(self) -> list[dict]:
        """The saves of stage 1's refinements, in global steps (the folder names the segment it resumed)."""
        offsets, out = self.segment_offsets(), []
        for run in sorted(self.dir.glob("refine_*")):
            seg = run.name.removeprefix("refine_").rsplit("_", 1)[0]
            out += [{"step": offsets.get(seg, 0) + s, "segment": run.name, "path": str(run / "saves" / str(s)),
                     "probe": p} for s, p in sorted(probes(run).items())]
        return out

    def refine_bracket(self) -> tuple[dict, dict] | None:
        """Two successive saves of one stage-1 segment, up to the bound one, whose probes straddle --init-probe
        while no save is within --refine-within of it: stage 1 jumped past the level between them."""
        b = self.bound()
        if b is None:
            return None
        upto = [s for s in self.stage1_saves() + self.refined_saves() if s["step"] <= b["step"]]
        target = self.args.init_probe
        if any(abs(s["probe"]["swap_changes_pick"] - target) <= self.args.refine_within for s in upto):
            return None
        saves = [s for s in self.stage1_saves() if s["step"] <= b["step"]]
        for lo, hi in zip(saves, saves[1:]):
            if lo["segment"] == hi["segment"] and hi["step"] - lo["step"] > 1 \
                    and lo["probe"]["swap_changes_pick"] < target <= hi["probe"]["swap_changes_pick"]:
                return lo, hi
        return None

    def bound(self) -> dict | None:
        """The first stage-1 save whose probe reaches the bar (the control), or None."""
        return next((s for s in self.stage1_saves() if s["probe"]["swap_changes_pick"] >= self.args.until_probe),
                    None)

    def init_save(self) -> dict | None:
        """Stage 2's start: the save up to the bound one whose probe is nearest --init-probe (the earliest on ties)."""
        b = self.bound()
        if b is None:
            return None
        upto = [s for s in self.stage1_saves() + self.refined_saves() if s["step"] <= b["step"]]
        return min(upto, key=lambda s: (abs(s["probe"]["swap_changes_pick"] - self.args.init_probe), s["step"]))

    def model(self, arm: str) -> Path:
        return self.dir / ARMS[arm][0] / "saves" / str(self.args.model_step)

    def stage2_done(self) -> bool:
        return all((self.model(a) / "cofact_world.json").is_file() for a in self.args.arms)

    def eval_done(self) -> bool:
        """Both models' results hold every intervention x split at --episodes."""
        for arm in self.args.arms:
            f = self.dir / "eval" / arm / "results.json"
            table = json.loads(f.read_text()).get("table", {}) if f.is_file() else {}
            if any(table.get(i, {}).get(s, {}).get("episodes") != self.args.episodes
                   for i in self.args.interventions for s in EVAL_SPLITS):
                return False
        return True

    def diagnosis_dir(self) -> Path:
        return self.dir.parent / "diag" / self.dir.name

    def diagnosed(self) -> dict:
        f = self.diagnosis_dir() / "diagnosis.json"
        return json.loads(f.read_text()) if f.is_file() else {}

    def diag_done(self) -> bool:
        found = self.diagnosed()
        return all(found.get(a, {}).get("episodes") == self.args.episodes for a in self.args.arms)

    def summary(self) -> dict:
        b, init = self.bound(), self.init_save()
        s = {"confounder": self.confounder, "seed": self.seed, "stage1_saves": self.stage1_saves(),
             "refined_saves": self.refined_saves(), "control": b, "init": init, "stage2": {}}
        for arm, (folder, _) in ARMS.items():
            s["stage2"][arm] = {"probes": {str(k): v for k, v in probes(self.dir / folder).items()},
                                "model": str(self.model(arm)) if (self.model(arm) / "cofact_world.json").is_file()
                                else None}
        return s

    def write_summary(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "cell.json").write_text(json.dumps(self.summary(), indent=1) + "\n")

    # ------------------------------------------------------------------ the stages; each returns True once done
    def world_flags(self, rate: float) -> list[str]:
        return ["--confounder", self.confounder, "--seed", str(self.seed), "--confounder-rate", str(rate),
                "--n-colours", "2", "--threads", str(self.args.threads), "--episodes", str(self.args.train_episodes)]

    def stage1(self) -> str:
        """Runs (or continues) the control until its probe reaches the bar."""
        if self.bound() is not None:
            return "done"
        segs = self.segments()
        last = segs[-1]
        if training_now(last) or trainings_under(self.dir.parent) >= self.args.trainings:  # --trainings at a time
            return "waiting"
        with locked(self.dir / "stage1.lock") as mine:
            if not mine:
                return "waiting"
            if last.exists() and (finished(last) or probes(last)):  # ended, or stopped halfway: go on from it
                if len(segs) > self.args.max_continuations:
                    log(f"{self.name}: not bound after {len(segs) - 1} continuations; giving up")
                    return "failed"
                last = self.dir / f"stage1_cont{len(segs)}"
            elif last.exists():  # kept aside: cofact-train-reach empties its train/ folder on start
                aside = last.with_name(f"{last.name}.stopped-{time.strftime('%H%M%S', time.gmtime())}")
                last.rename(aside)
                log(f"{self.name}: {last.name} was stopped before its first save (kept as {aside.name}); running it "
                    "again")
            before = self.stage1_saves()
            if last.name == "stage1":
                extra = ["--steps", str(self.args.stage1_steps)]
            else:
                init = before[-1]
                log(f"{self.name}: probe {100 * init['probe']['swap_changes_pick']:.1f}% at step {init['step']} "
                    f"(below {self.args.until_probe:.0%}): continuing from it in {last.name}")
                extra = ["--init-from", init["path"], "--steps", str(self.args.continue_steps)]
            log(f"{self.name}: stage 1 in {last}")
            share_dataset(last, segs)
            rc = train_reach(last, [*self.world_flags(0.0), "--no-cofact", "--lr", STAGE1_LR, *extra,
                                    "--save-every", str(self.args.save_every),
                                    "--until-probe", str(self.args.until_probe)])
            self.write_summary()
            if rc != 0 and not probes(last):
                log(f"{self.name}: cofact-train-reach exited {rc} before its first save (see {last}.log)")
                return "failed"
        return "ran"

    def refine(self) -> str:
        """Resumes stage 1 from the save below a jump past --init-probe, with finer saves up to the one above."""
        bracket = self.refine_bracket()
        if bracket is None:
            return "done"
        lo, hi = (int(Path(s["path"]).name) for s in bracket)  # the steps within their segment
        seg = self.dir / bracket[0]["segment"]
        run = self.dir / f"refine_{seg.name}_{lo}"
        if finished(run):
            return "done"
        if training_now(run):
            return "waiting"
        checkpoint = seg / "train" / "checkpoints" / f"{lo:06d}"
        if not checkpoint.is_dir():
            log(f"{self.name}: no lerobot checkpoint {checkpoint} to refine from; stage 2 starts from the nearest save")
            return "done"
        if trainings_under(self.dir.parent) >= self.args.trainings:
            return "waiting"
        every = max(1, (hi - lo) // self.args.refine_saves)
        log(f"{self.name}: no save within {self.args.refine_within:.0%} of probe {self.args.init_probe:.1%} (step "
            f"{bracket[0]['step']}: {100 * bracket[0]['probe']['swap_changes_pick']:.1f}%, step {bracket[1]['step']}: "
            f"{100 * bracket[1]['probe']['swap_changes_pick']:.1f}%): resuming {seg.name} at its step {lo} with a save "
            f"every {every} steps")
        rc = train_reach(run, [*self.world_flags(0.0), "--no-cofact", "--lr", STAGE1_LR, "--resume-from",
                               str(checkpoint), "--save-every", str(every), "--stop-at", str(hi)])
        if rc != 0:  # marked done: not retried; stage 2 takes the nearest of whatever saves it assembled
            (run / ".done").write_text(f"exited {rc}\n")
            log(f"{self.name}: the refinement exited {rc} (see {run}.log); stage 2 starts from the nearest save")
        self.write_summary()
        return "ran"

    def stage2(self) -> str:
        if self.stage2_done():
            return "done"
        if self.init_save() is None:
            return "waiting"
        with locked(self.dir / "stage2.lock") as mine:
            if not mine:
                return "waiting"
            if self.refine() == "waiting":
                return "waiting"
            init = self.init_save()
            for arm in self.args.arms:
                folder, flags = ARMS[arm]
                if (self.model(arm) / "cofact_world.json").is_file():
                    continue
                run = self.dir / folder
                if training_now(run) or trainings_under(self.dir.parent) >= self.args.trainings:
                    return "waiting"
                log(f"{self.name}: stage 2 {arm} from step {init['step']} "
                    f"(probe {100 * init['probe']['swap_changes_pick']:.1f}%)")
                share_dataset(run, [self.dir / f for f, _ in ARMS.values()])
                rc = train_reach(run, [*self.world_flags(self.args.ft_rate), "--init-from", init["path"],
                                       "--steps", str(self.args.ft_steps), "--lr", str(self.args.ft_lr),
                                       "--save-every", str(self.args.ft_save_every), "--log-freq", "10", *flags],
                                 stop_at_save=self.args.model_step)
                if rc != 0 and not (self.model(arm) / "cofact_world.json").is_file():
                    log(f"{self.name}: the {arm} fine-tune exited {rc} without its model (see {run}.log)")
                    return "failed"
            self.write_summary()
        return "ran"

    def evaluate(self) -> str:
        if self.eval_done():
            return "done"
        if not self.stage2_done():
            return "waiting"
        import bench_reach

        with locked(self.dir / "eval.lock") as mine:
            if not mine:
                return "waiting"
            control = self.bound()["path"]
            for arm in self.args.arms:
                log(f"{self.name}: evaluating {arm} ({self.args.episodes} episodes a cell) against the control "
                    f"at step {self.bound()['step']}")
                rc = bench_reach.main(["--ckpt", str(self.model(arm)), "--name", arm, "--control", control,
                                       "--out", str(self.dir / "eval"), "--episodes", str(self.args.episodes),
                                       "--workers", str(self.args.workers), "--threads", str(self.args.threads),
                                       "--ready-timeout", str(self.args.ready_timeout),
                                       "--probe-scenes", str(self.args.probe_scenes), "--only", "table",
                                       "--skip-instruction-removed", "--allow-uncalibrated",
                                       "--splits", *EVAL_SPLITS, "--interventions", *self.args.interventions])
                if rc != 0:
                    raise RuntimeError(f"bench_reach.py exited {rc} for {self.name} {arm}")
        return "ran"

    def diagnose(self) -> str:
        if self.diag_done():
            return "done"
        if not self.stage2_done():
            return "waiting"
        import reach_diagnosis

        with locked(self.dir / "diag.lock") as mine:
            if not mine:
                return "waiting"
            for arm in self.args.arms:
                if self.diagnosed().get(arm, {}).get("episodes") == self.args.episodes:
                    continue
                log(f"{self.name}: diagnosing {arm} ({self.args.episodes} conflict episodes)")
                rc = reach_diagnosis.main(["--ckpt", str(self.model(arm)), "--name", arm, "--episodes",
                                           str(self.args.episodes), "--threads", str(self.args.threads),
                                           "--out", str(self.diagnosis_dir())])
                if rc != 0:
                    raise RuntimeError(f"reach_diagnosis.py exited {rc} for {self.name} {arm}")
        return "ran"


def parse_cell(text: str) -> tuple[str, int]:
    conf, _, seed = text.partition(":")
    if not seed.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: a cell is CONFOUNDER:SEED, e.g. size:0")
    return conf, int(seed)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("runs/confounders"))
    p.add_argument("--cells", nargs="+", type=parse_cell, default=[parse_cell(c) for c in (
        "brightness:0", "place:0", "size:0", "brightness:1", "place:1", "size:1")], help="CONFOUNDER:SEED ...")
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
    cells = [Cell(args.root, c, s, args) for c, s in args.cells]
    # stage 2 and the evaluations of a cell come before later cells' stage 1, so cells finish one by one
    order = [("eval", Cell.evaluate), ("diag", Cell.diagnose), ("stage2", Cell.stage2), ("stage1", Cell.stage1)]
    while True:
        states = []
        for stage, work in order:
            if stage not in args.stages:
                continue
            for cell in cells:
                states.append(work(cell))
                if states[-1] == "ran":
                    break
            if states[-1:] == ["ran"]:
                break
        for cell in cells:
            if cell.dir.exists():
                cell.write_summary()
        if "ran" in states:
            continue
        if "waiting" not in states or args.once:
            break
        time.sleep(args.poll_s)
    for cell in cells:
        state = ("evaluated and diagnosed" if cell.eval_done() and cell.diag_done() else
                 "evaluated" if cell.eval_done() else "stage 2 done" if cell.stage2_done() else
                 f"control bound at step {cell.bound()['step']}" if cell.bound() else "stage 1 not bound")
        log(f"{cell.name}: {state}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
