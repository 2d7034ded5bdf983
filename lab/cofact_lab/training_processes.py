"""The training processes of drivers that share a folder: which cofact-train-reach runs write where (read from
/proc), exclusive stage locks, and one training started in its own session, kept at the driver's niceness and
stopped as a whole process group."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

TRAINER = "cofact-train-reach"


def out_flag(argv: list[str]) -> str | None:
    """The value of --out in a command line (`--out X` or `--out=X`), or None."""
    for i, a in enumerate(argv):
        if a.startswith("--out="):
            return a.split("=", 1)[1]
        if a == "--out" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def training_outs(program: str = TRAINER, proc: Path = Path("/proc")) -> list[Path]:
    """The --out folders of every PROGRAM running on this machine (from each process's own argv: the program
    itself, or a script an interpreter runs)."""
    found = []
    for entry in proc.glob("[0-9]*"):
        try:
            argv = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
            cwd = Path(os.readlink(entry / "cwd"))
        except OSError:  # gone meanwhile, or another user's
            continue
        if not any(Path(a).name == program for a in argv[:2]):
            continue
        out = out_flag(argv)
        if out:  # a relative --out is relative to that process's working directory
            found.append((cwd / out).resolve())
    return found


@contextmanager
def locked(path: Path) -> Iterator[bool]:
    """An exclusive, non-blocking lock; yields False when another process holds it."""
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


def keep_niceness(pid: int) -> None:
    """A new session is a new scheduling autogroup on Linux, where the niceness it inherited counts only against its
    own processes: give the group this process's, so that a niced driver's training stays in the background."""
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    if nice > 0:
        try:
            Path(f"/proc/{pid}/autogroup").write_text(str(nice))
        except OSError:  # no autogroups (another OS, or a kernel without them)
            pass


def trainer_command(program: str = TRAINER) -> str:
    """PROGRAM beside this interpreter (the environment's console script) when it is there, else from PATH."""
    exe = Path(sys.executable).with_name(program)
    return str(exe) if exe.exists() else program


class Trainings:
    """The training runs under one root: how many go on (this driver's and other drivers'), and one run started,
    watched and stopped. `command` is the trainer's command line before `--out RUN FLAGS`."""

    def __init__(self, root: Path, limit: int = 1, command: list[str] | None = None, program: str = TRAINER,
                 poll_s: float = 5.0, log: Callable[[str], None] = print):
        self.root, self.limit, self.program, self.poll_s, self.log = root, limit, program, poll_s, log
        self.command = command or [trainer_command(program)]

    def outs(self) -> list[Path]:
        return training_outs(self.program)

    def running(self, run: Path) -> bool:
        """Whether a trainer (a driver that stopped, or another one) is writing RUN now: it is waited for."""
        return run.resolve() in self.outs()

    def under_root(self) -> int:
        """How many trainers (ours are waited for, so these are other drivers') write below the root."""
        here = self.root.resolve()
        return sum(here in o.parents for o in self.outs())

    def full(self) -> bool:
        """Whether --trainings runs already go on under the root."""
        return self.under_root() >= self.limit

    def busy(self, run: Path) -> bool:
        """RUN is being written, or no further training may start now."""
        return self.running(run) or self.full()

    def train(self, run: Path, flags: list[str], stop_when: Callable[[], bool] | None = None,
              stopped_note: str = "stopped") -> int:
        """The trainer --out RUN FLAGS in its own session, its console in RUN.log; stopped (its whole process group)
        once `stop_when()` holds, or when this driver is interrupted. Returns its exit status (0 when stopped by
        `stop_when`); marks the run done (`.done`) unless it failed."""
        run.parent.mkdir(parents=True, exist_ok=True)
        self.log(f"  $ {self.program} --out {run} {' '.join(flags)}")
        with open(run.with_suffix(".log"), "w") as console:
            proc = subprocess.Popen([*self.command, "--out", str(run), *flags], stdout=console,
                                    stderr=subprocess.STDOUT, start_new_session=True)
            keep_niceness(proc.pid)
            try:
                while proc.poll() is None:
                    time.sleep(self.poll_s)
                    if stop_when is not None and stop_when():
                        stop_group(proc)
                        run.mkdir(parents=True, exist_ok=True)
                        (run / ".done").write_text(stopped_note + "\n")
                        return 0
            except BaseException:
                stop_group(proc)
                raise
        if proc.returncode == 0:
            run.mkdir(parents=True, exist_ok=True)
            (run / ".done").write_text("finished\n")
        return proc.returncode


def stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the process group a session leader heads (its data loaders and children too), then its exit."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:  # already gone
        pass
    proc.wait()
