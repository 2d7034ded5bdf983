"""cofact_lab.training_processes on real processes: which trainer writes where (from /proc), stage locks, a
training's exit status, its whole process group stopped on request or on interruption, and its niceness kept in
its own session."""

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cofact_lab.training_processes import TRAINER, Trainings, keep_niceness, locked, out_flag, training_outs

# a stand-in trainer: prints its argv, starts a grandchild in its process group, then behaves as its flags say
STAND_IN = textwrap.dedent("""\
    import subprocess, sys, time
    from pathlib import Path
    argv = sys.argv[1:]
    out = Path(argv[argv.index("--out") + 1])
    print("argv", *argv, flush=True)
    if "--exit" in argv:
        sys.exit(int(argv[argv.index("--exit") + 1]))
    child = subprocess.Popen(["sleep", "120"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "grandchild.pid").write_text(str(child.pid))
    time.sleep(120)
""")


@pytest.fixture
def stand_in(tmp_path) -> Path:
    path = tmp_path / "bin" / TRAINER
    path.parent.mkdir()
    path.write_text(STAND_IN)
    return path


def alive(pid: int) -> bool:
    """Whether PID runs (a zombie, exited but not yet reaped by its parent, counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_for(condition, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_out_flag_reads_both_spellings_and_none():
    assert out_flag(["x", "--out", "a/b", "--steps", "3"]) == "a/b"
    assert out_flag(["x", "--steps", "3", "--out=c"]) == "c"
    assert out_flag(["x", "--out"]) is None and out_flag(["x"]) is None


def test_training_outs_finds_the_trainers_own_out_relative_to_its_working_directory(tmp_path, stand_in):
    work = tmp_path / "work"
    work.mkdir()
    trainer = subprocess.Popen([sys.executable, str(stand_in), "--out", "runs/a"], cwd=work,
                               stdout=subprocess.DEVNULL, start_new_session=True)
    other = subprocess.Popen(["sleep", "60", "--out", str(tmp_path / "runs" / "b")])  # not the trainer: ignored
    try:
        wait_for(lambda: (work / "runs" / "a").resolve() in training_outs())
        outs = training_outs()
        assert (tmp_path / "runs" / "b").resolve() not in outs
        trainings = Trainings(work / "runs", limit=1)
        assert trainings.running(work / "runs" / "a") and not trainings.running(work / "runs" / "c")
        assert trainings.under_root() == 1 and trainings.full() and trainings.busy(work / "runs" / "c")
        assert Trainings(work / "runs", limit=2).busy(work / "runs" / "c") is False
        assert Trainings(tmp_path / "elsewhere").under_root() == 0
    finally:
        os.killpg(trainer.pid, 9)
        other.kill()
        for p in (trainer, other):
            p.wait()
    assert (work / "runs" / "a").resolve() not in training_outs()


def test_a_lock_is_exclusive_until_released(tmp_path):
    path = tmp_path / "cell" / "stage1.lock"
    with locked(path) as first:
        with locked(path) as second:
            assert first is True and second is False
        holder = subprocess.run([sys.executable, "-c", "import sys, fcntl; f = open(sys.argv[1], 'w'); "
                                 "fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)", str(path)], capture_output=True)
        assert holder.returncode != 0 and b"BlockingIOError" in holder.stderr  # another process is refused too
    with locked(path) as again:
        assert again is True


def test_a_training_that_exits_returns_its_status_and_is_marked_done_only_on_success(tmp_path, stand_in):
    trainings = Trainings(tmp_path, command=[sys.executable, str(stand_in)], poll_s=0.05, log=lambda m: None)
    run = tmp_path / "runs" / "failing"
    assert trainings.train(run, ["--exit", "3"]) == 3
    assert not (run / ".done").exists()
    assert "argv --out" in run.with_suffix(".log").read_text()  # its console goes to RUN.log
    ok = tmp_path / "runs" / "ok"
    assert trainings.train(ok, ["--exit", "0"]) == 0
    assert (ok / ".done").read_text() == "finished\n"


def test_stopping_a_training_stops_its_whole_process_group(tmp_path, stand_in):
    trainings = Trainings(tmp_path, command=[sys.executable, str(stand_in)], poll_s=0.05, log=lambda m: None)
    run = tmp_path / "runs" / "ft"
    rc = trainings.train(run, ["--steps", "600"], stop_when=lambda: (run / "grandchild.pid").is_file(),
                         stopped_note="stopped after the step-200 save")
    assert rc == 0 and (run / ".done").read_text() == "stopped after the step-200 save\n"
    grandchild = int((run / "grandchild.pid").read_text())
    wait_for(lambda: not alive(grandchild), timeout=30)  # the trainer's own children go with it
    assert run.resolve() not in training_outs()


def test_an_interrupted_driver_takes_its_training_down_with_it(tmp_path, stand_in):
    trainings = Trainings(tmp_path, command=[sys.executable, str(stand_in)], poll_s=0.05, log=lambda m: None)
    run = tmp_path / "runs" / "s1"

    def interrupt() -> bool:
        if (run / "grandchild.pid").is_file():
            raise KeyboardInterrupt
        return False

    with pytest.raises(KeyboardInterrupt):
        trainings.train(run, [], stop_when=interrupt)
    grandchild = int((run / "grandchild.pid").read_text())
    wait_for(lambda: not alive(grandchild), timeout=30)
    assert not (run / ".done").exists() and run.resolve() not in training_outs()


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="no scheduling autogroups on this kernel")
def test_a_niced_drivers_training_keeps_its_niceness_in_its_own_session():
    code = ("import os, subprocess, sys\n"
            "from cofact_lab.training_processes import keep_niceness\n"
            "nice = os.nice(7)\n"
            "p = subprocess.Popen(['sleep', '30'], start_new_session=True)\n"
            "before = open(f'/proc/{p.pid}/autogroup').read()\n"
            "keep_niceness(p.pid)\n"
            "print(nice, before.split()[-1], open(f'/proc/{p.pid}/autogroup').read().split()[-1])\n"
            "p.kill()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=os.environ)
    assert out.returncode == 0, out.stderr
    nice, before, after = out.stdout.split()
    assert before == "0" and after == nice != "0"  # a new session starts at niceness 0; it is given the driver's
    # an un-niced driver leaves the group alone
    p = subprocess.Popen(["sleep", "30"], start_new_session=True)
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) == 0:
            keep_niceness(p.pid)
            assert Path(f"/proc/{p.pid}/autogroup").read_text().split()[-1] == "0"
    finally:
        p.kill()
        p.wait()
