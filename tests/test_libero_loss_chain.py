"""python -m cofact_lab.libero_loss_chain: the stages of a training chain on one step axis."""

import json
import subprocess
import sys

from cofact_lab import libero_loss_chain as lc


def run_dir(root, name, curve, **settings):
    d = root / name
    d.mkdir()
    (d / "loss.json").write_text(json.dumps({"curve": curve, "parts": [{"from_step": 0}],
                                             "dataset": "/abs/path/dataset", "settings": settings}))
    return d


def test_each_stage_starts_where_the_last_ended_and_the_files_hold_no_paths(tmp_path):
    a = run_dir(tmp_path, "a", [[10, 1.0], [5000, 0.02], [5060, 0.02]], steps=5000, lr=1e-3, patch=16,
                dataset="/abs/path")
    b = run_dir(tmp_path, "b", [[10, 0.04], [1500, 0.03], [1530, 0.03]], steps=2000, lr=5e-4, patch=12,
                init_from="/abs/runs/a/train/checkpoints/005000/pretrained_model")
    c = run_dir(tmp_path, "c", [[10, 0.03], [2500, 0.02]], steps=2500, lr=3e-4,
                init_from="/abs/runs/b/train/checkpoints/001500/pretrained_model")
    stages = lc.chain([a, b, c])
    # each stage starts at the save it started from: steps logged past it by the run before are left out
    assert [s["step_offset_in_chain"] for s in stages] == [0, 5000, 6500]
    assert stages[0]["curve"][-1] == [5000, 0.02] and stages[1]["curve"][-1] == [1500, 0.03]
    assert stages[0]["settings"]["patch"] == 16
    assert stages[1]["settings"] == {"steps": 2000, "lr": 5e-4, "init_from_step": 5000}  # its model is the save's
    out = tmp_path / "docs"
    assert lc.main([str(a), str(b), str(c), "--names", "plain", "ft60", "ft88", "--out", str(out)]) == 0
    assert (out / "loss_chain.png").stat().st_size > 1000
    written = (out / "loss_ft60.json").read_text()
    assert json.loads(written)["curve"] == [[10, 0.04], [1500, 0.03]] and "/abs/" not in written
    assert "/abs/" not in (out / "loss_plain.json").read_text()


def test_a_folder_that_is_not_a_run_is_one_line(tmp_path):
    a = run_dir(tmp_path, "a", [[10, 1.0]])
    r = subprocess.run([sys.executable, "-m", "cofact_lab.libero_loss_chain", str(a), str(tmp_path / "nope"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "no loss.json in" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "cofact_lab.libero_loss_chain", str(a), "--names", "x", "y",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "1 runs but 2 --names" in r.stderr


def test_runs_side_by_side_each_start_at_step_0_and_a_written_curve_counts_as_a_run(tmp_path):
    plain = run_dir(tmp_path, "plain", [[10, 1.9], [4000, 0.03]], steps=4000, cofact=False, patch=16)
    out = tmp_path / "docs"
    assert lc.main([str(plain), "--names", "plain", "--out", str(out)]) == 0
    recipe = run_dir(tmp_path, "recipe", [[10, 1.8], [2000, 0.05], [4000, 0.04]], steps=4000, cofact=True, patch=16)
    # the plain run's directory gone: its curve as this tool wrote it stands in for it
    stages = lc.chain([out / "loss_plain.json", recipe], side_by_side=True)
    assert [s["step_offset_in_chain"] for s in stages] == [0, 0]
    assert stages[0]["run"] == "plain" and stages[0]["curve"][-1] == [4000, 0.03]
    assert stages[1]["curve"][-1] == [4000, 0.04] and stages[1]["settings"]["cofact"] is True
    assert [s["step_offset_in_chain"] for s in lc.chain([out / "loss_plain.json", recipe])] == [0, 4000]  # chained
    assert lc.main([str(out / "loss_plain.json"), str(recipe), "--names", "plain", "recipe", "--side-by-side",
                    "--out", str(tmp_path / "both")]) == 0
    assert (tmp_path / "both" / "loss_runs.png").stat().st_size > 1000
    assert not (tmp_path / "both" / "loss_chain.png").exists()
