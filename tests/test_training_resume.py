"""cofact-train-reach --resume-from: going on with a run from one of its lerobot checkpoints, with finer saves.
Apart from test_training.py so that the suite's workers run the two at once."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from test_training import SMALL_RUN

pytestmark = pytest.mark.train


def test_resume_goes_on_with_a_run_from_one_of_its_saves_with_finer_saves(tmp_path):
    """--resume-from RUN/train/checkpoints/STEP: lerobot-train's resume (the run's optimizer, schedule and data
    order) up to --stop-at, probing each of its saves, on the run's own demonstrations."""
    from cofact_lab import reach_train

    run = tmp_path / "run"
    flags = ["--confounder-rate", "1.0", "--seed", "3", "--no-cofact", *SMALL_RUN]
    done = subprocess.run([sys.executable, "-m", "cofact_lab.reach_train", "--out", str(run), "--steps", "6",
                           "--save-every", "3", *flags,
                           "--log-freq", "3"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    saved = run / "train" / "checkpoints" / "000003"
    fine = tmp_path / "fine"
    done = subprocess.run([sys.executable, "-m", "cofact_lab.reach_train", "--out", str(fine), "--resume-from",
                           str(saved), "--save-every", "2", "--stop-at", "6", *flags, "--log-freq", "1"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "resuming" in done.stdout and "--stop-at 6 at step 6: stopping" in done.stdout
    assert sorted(json.loads((fine / "probe.json").read_text()), key=int) == ["4", "6"]
    assert not (fine / "dataset").exists()  # the run's own demonstrations
    record = json.loads((fine / "saves" / "4" / "cofact_world.json").read_text())
    assert record["steps"] == 4 and record["resumed_from"] == str(saved)
    assert [s for s, _ in json.loads((fine / "loss.json").read_text())["curve"]] == [4, 5, 6]

    def lr_at(log: Path, step: int) -> float:  # lerobot logs the mean learning rate since its last log line
        return float(re.search(rf"\bstep:{step} .*?\blr:(\S+)", log.read_text()).group(1))

    # the schedule goes on where it was, not from a new warm-up: steps 4-6 at the original run's rates
    resumed = [lr_at(fine / "train.log", step) for step in (4, 5, 6)]
    assert sum(resumed) / 3 == pytest.approx(lr_at(run / "train.log", 6), rel=0.05)
    assert resumed == sorted(resumed, reverse=True)
    # another seed is another run's data: refused in one line
    with pytest.raises(SystemExit) as refused:
        reach_train.main(["--out", str(tmp_path / "y"), "--resume-from", str(saved), "--save-every", "1",
                          "--stop-at", "6", "--confounder-rate", "1.0", "--no-cofact", *SMALL_RUN])
    assert str(refused.value).startswith("cofact-train-reach: ") and "\n" not in str(refused.value)
    assert "(seed differ" in str(refused.value)
