"""`cofact-client piper trials`: a series of scored trials, the paper's protocol.

Before each trial the operator is told what to set up (task, condition, reset) and the client waits for
Enter; the trial runs to --max-steps or until the operator types `s` + Enter; the operator then labels it
y/n (a note may follow). The operator is not told the mode (blind labels). Modes and conditions are
interleaved in a seeded, balanced order (trials.py). Each trial is recorded under OUT/trials/NNN: both
cameras as video, steps.jsonl; OUT/trials.jsonl gets its record (steps, round trip, seams, safety clamps,
label, the parameters sent and those the server applied). Rerunning the same command resumes; other settings
are refused. Ctrl-C mid-trial: the arm holds, the trial is recorded as aborted (run again on resume, never
counted as a failure), exit 2. Each mode is an intervention's name (none, ccr, opg, opg+ccr, cfg, add, sub),
which pins its server mode, gamma and beta. The report (report.json, report.txt, report.png) is written when the
session ends, every trial done: until then the operator sees no figure per mode (the block order would tell
the modes of the trials left). `--report-only --out DIR` writes it from the session folder alone, at any time.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cofact_piper.piper_settings import TrialSeries

PROG = "cofact-client piper trials"


def add_trials_parser(subparsers) -> argparse.ArgumentParser:
    from cofact_piper.piper_cli import add_arguments

    p = subparsers.add_parser("trials", help="a scored, resumable series of trials (the paper's protocol)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.add_argument("--trials", type=int, default=100, help="trials per task x condition x mode")
    p.add_argument("--conditions", default="standard", help="comma-separated, e.g. standard,ood")
    p.add_argument("--modes", default="none,opg+ccr", help="comma-separated interventions (none, ccr, opg, opg+ccr, "
                   "cfg, add, sub), each pinning its mode, gamma and beta; --gamma/--beta set the strengths of the "
                   "parts each one turns on")
    p.add_argument("--seed", type=int, default=0, help="seeds the trial order")
    p.add_argument("--out", required=True, help="session directory (rerun the same command to resume)")
    p.add_argument("--report-only", action="store_true",
                   help="write the report of the session in --out and exit (the other flags are not needed)")
    p.set_defaults(run=run_trials, max_steps=300)
    return p


def settings_of(series: TrialSeries) -> dict:
    """What a resumed session must share with the one it continues (each mode's parameters among them)."""
    from cofact_piper.trials import mode_params

    run, control = series.run, series.run.control
    return {"tasks": list(series.tasks), "conditions": list(series.conditions), "modes": list(series.modes),
            "interventions": {m: mode_params(m, run.beta, run.gamma) for m in series.modes},
            "trials": series.trials, "seed": series.seed,
            "max_steps": control.max_steps, "hz": control.hz, "action_deadline_s": control.action_deadline_s,
            "replan_steps": control.replan_steps, "gamma": run.gamma, "beta": run.beta, "rtc": control.rtc,
            "rtc_horizon": control.rtc_horizon, "instruction": series.instruction}


def _fail(message: str, code: int = 2) -> int:
    print(f"{PROG}: {message}", file=sys.stderr)
    return code


def run_trials(args: argparse.Namespace) -> int:
    """The subcommand: the parsed flags become one TrialSeries here, and only that goes further."""
    from cofact_piper.piper_settings import trials_from_args
    from cofact_piper.tasks import TASKS
    from cofact_piper.trials import Session, SessionError, mode_params, remaining, trial_plan

    if args.report_only:
        return _report_only(Path(args.out))
    try:
        series = trials_from_args(args)
    except ValueError as exc:  # a bad TLS flag
        return _fail(str(exc))
    tasks, conditions, modes = list(series.tasks), list(series.conditions), list(series.modes)
    if not tasks or any(t not in TASKS for t in tasks):
        return _fail(f"--task {args.task!r}: expected task ids from {', '.join(TASKS)}, comma-separated")
    if series.trials < 1 or not conditions or not modes or len(set(modes)) != len(modes):
        return _fail("--trials must be >= 1, --conditions and --modes non-empty and --modes without repeats")
    try:
        for m in modes:
            mode_params(m, series.run.beta, series.run.gamma)
    except ValueError as exc:
        return _fail(str(exc))
    plan = trial_plan(tasks, conditions, modes, series.trials, series.seed)
    session = Session(series.out, settings_of(series))
    try:
        records = session.open(plan)
    except SessionError as exc:
        return _fail(str(exc))
    title = _title(plan, series.trials)
    todo = remaining(plan, records)
    if not todo:
        print(f"all {len(plan)} trials of {series.out} are done")
        return _report(session, plan, modes, title)
    return _run_session(series, session, plan, todo, modes, title)


def _title(plan: list[dict], trials: int) -> str:
    return f"PiPer trials, {len(plan)} planned ({trials} per task x condition x mode)"


def _report_only(out: Path) -> int:
    """The report of a session folder, from its plan.json alone (the settings it was started with)."""
    from cofact_piper.trials import Session

    plan_file = out / "plan.json"
    try:
        saved = json.loads(plan_file.read_text())
        settings, plan = saved["settings"], saved["plan"]
    except FileNotFoundError:
        return _fail(f"{out}: no trial session here (no plan.json); pass the --out of a session")
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        return _fail(f"{plan_file}: not a trial session's plan ({type(exc).__name__}: {exc})")
    return _report(Session(out, settings), plan, settings["modes"], _title(plan, settings["trials"]))


def _report(session, plan, modes, title) -> int:
    from cofact_piper.trial_report import table, write_report

    summary = write_report(session.out, plan, session.records(), modes, title, session.settings["conditions"])
    print(table(summary))
    print(f"report: {session.out / 'report.json'}, {session.out / 'report.png'}")
    return 0


def _run_session(series: TrialSeries, session, plan, todo, modes, title) -> int:
    from cofact_piper.arm import ArmError
    from cofact_piper.cameras import CameraError
    from cofact_piper.piper_arm import PiperArm
    from cofact_piper.piper_cli import policy_or_report
    from cofact_piper.trials import Operator, remaining

    run = series.run
    fake_arm = None
    if run.arm.fake:
        from cofact_piper.fake_piper import FakePiper

        fake_arm = FakePiper(run.arm.can).start()
    try:
        try:
            arm = PiperArm(run.arm.can, virtual=run.arm.virtual)
        except ArmError as exc:
            return _fail(str(exc))
        opened = policy_or_report(run.connection, run.action_space, PROG, arm)
        if opened is None:
            return 2
        policy, meta = opened
        try:
            cameras = run.cameras.open()
        except CameraError as exc:
            arm.close()
            policy.close()
            return _fail(str(exc))
        operator = Operator(sys.stdin, sys.stdout, estop_word=run.arm.estop_key)
        try:
            code = TrialRunner(series, session, arm, policy, meta, cameras, operator).run(plan, todo)
        finally:
            arm.close()
            policy.close()
    finally:
        if fake_arm:
            fake_arm.stop()
    left = remaining(plan, session.records())
    if left:  # blind: no figure per mode while trials are left (the block order would tell their modes)
        print(f"{len(plan) - len(left)} of {len(plan)} trials done; the report is written once every trial is done "
              f"(or now with: {PROG} --out {session.out} --report-only)")
        return code
    _report(session, plan, modes, title)
    return code


class TrialRunner:
    def __init__(self, series: TrialSeries, session, arm, policy, meta, cameras, operator):
        self.series, self.session, self.arm, self.policy, self.meta = series, session, arm, policy, meta
        self.top, self.wrist = cameras
        self.operator = operator
        self.moving = False
        self.estopped = False
        self.in_trial = False
        self.aborted = False
        self.loop = None
        operator.on_estop = self._estop

    def _estop(self) -> None:
        self.estopped = True
        if self.loop is not None:
            self.loop.stop_requested.set()
        self.arm.emergency_stop()

    def _sigint(self, signum, frame) -> None:
        if self.in_trial:  # abort this trial: the loop stops, the arm holds, the trial is recorded as aborted
            self.aborted = True
            self.loop.stop_requested.set()
        else:
            raise KeyboardInterrupt

    def run(self, plan, todo) -> int:
        from cofact_client.runtime.robot import RobotError
        from cofact_piper.bring_up import bring_up
        from cofact_piper.piper_cli import hold_unless_estopped

        previous = {s: signal.signal(s, self._sigint) for s in (signal.SIGINT, signal.SIGTERM)}
        previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda signum, frame: self._estop())
        try:
            bring_up(self.arm, self.series.run.arm.can, self.series.run.arm.enable_timeout_s)
            self.moving = True
            done_before = len(plan) - len(todo)
            for n, trial in enumerate(todo):
                code = self._one(trial, done_before + n + 1, len(plan))
                if code is not None:
                    return code
            return 0
        except RobotError as exc:  # the arm's (ArmError) or a home pose not reached
            return _fail(str(exc), 3)
        except KeyboardInterrupt:
            return _fail("stopped between trials (Ctrl-C); the arm holds; rerun the same command to resume")
        finally:
            hold_unless_estopped(self.arm, self.moving, self.estopped)
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _one(self, trial: dict, number: int, total: int) -> int | None:
        from cofact_piper.bring_up import hold_on_exit
        from cofact_piper.piper_cli import loop_config, safety_filter
        from cofact_piper.piper_robot import home, piper_loop
        from cofact_piper.tasks import TASKS
        from cofact_piper.trial_video import RecordingCamera
        from cofact_piper.trials import CONDITIONS, mode_params

        run, op = self.series.run, self.operator
        control = run.control
        instruction = self.series.instruction or TASKS[trial["task"]]
        if run.arm.home:
            home(self.arm, safety_filter(control), control.hz)
        setup = CONDITIONS.get(trial["condition"], f"the {trial['condition']} set-up")
        line = op.line(f"\ntrial {number}/{total} (#{trial['index']}): task {trial['task']} ({instruction!r}) in "
                       f"{setup}. Reset the scene, then press Enter (q + Enter ends the session here; s + Enter "
                       "during the trial stops it)")
        if line is None or line.lower() == "q":
            op.say("session paused; rerun the same command to resume")
            return 0
        tdir = self.session.trial_dir(trial["index"])
        top = RecordingCamera(self.top, tdir / "top.mp4", control.hz)
        wrist = RecordingCamera(self.wrist, tdir / "wrist.mp4", control.hz)
        cofact = mode_params(trial["mode"], run.beta, run.gamma)
        started = time.time()
        with (tdir / "steps.jsonl").open("w", buffering=1) as steps:  # line-buffered: a crash keeps the steps
            self.loop = loop = piper_loop(self.arm, top, wrist, self.policy,
                                          loop_config(control, self.meta, instruction, cofact),
                                          safety_filter(control),
                                          recorder=lambda r: steps.write(json.dumps(r) + "\n"))
            self.in_trial, self.aborted = True, False
            watcher = _StopWatcher(op, loop)
            try:
                report = loop.run()
            finally:
                self.in_trial = False
                watcher.done = True
                if not self.estopped:
                    hold_on_exit(self.arm)  # between trials the arm holds where the trial left it
                top.finish()
                wrist.finish()
        applied = (loop.broker.last_reply or {}).get("cofact") or {}
        applied = {k: applied[k] for k in ("mode", "gamma", "beta") if k in applied} or None
        record = {**trial, "instruction": instruction, "cofact": cofact, "applied": applied, "started": started,
                  "duration_s": time.time() - started, "steps": report.steps, "stopped_by":
                  "operator" if watcher.stopped else ("emergency stop" if self.estopped else report.stopped_by),
                  "latency_ms_mean": report.latency_ms_mean, "seams": report.seams, "seam_mean": report.seam_mean,
                  "seam_max": report.seam_max, "limited_commands": report.limited_commands,
                  "policy_commands": report.policy_commands, "policy_errors": report.policy_errors,
                  "held_for_stale_actions": report.held_for_stale_actions,
                  "held_for_stale_feedback": report.held_for_stale_feedback,
                  "videos": [f"trials/{tdir.name}/top.mp4", f"trials/{tdir.name}/wrist.mp4"]}
        if self.aborted or self.estopped:
            self.session.append({**record, "status": "aborted", "success": None, "note": ""})
            why = "emergency stop" if self.estopped else "Ctrl-C"
            return _fail(f"trial #{trial['index']} aborted ({why}) after {report.steps} steps; the arm holds; it is "
                         "recorded as aborted and runs again when the same command is rerun")
        label = op.label()
        if label is None:
            self.session.append({**record, "status": "aborted", "success": None, "note": "no label"})
            return _fail(f"standard input closed before trial #{trial['index']} was labelled; it is recorded as "
                         "aborted; rerun the same command to resume")
        self.session.append({**record, "status": "done", "success": label[0], "note": label[1]})
        return None


class _StopWatcher:
    """Polls the operator's queue during a trial: `s` + Enter stops the loop (the operator's stop)."""

    def __init__(self, operator, loop):
        import threading

        self.done, self.stopped = False, False

        def watch():
            while not self.done and not loop.stop_requested.is_set():
                if operator.stop_pressed():
                    self.stopped = True
                    loop.stop_requested.set()
                    return
                time.sleep(0.05)

        threading.Thread(target=watch, daemon=True).start()
