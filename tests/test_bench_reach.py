"""bench/bench_reach.py's pipeline at a few episodes a cell (the figures need 200; this checks the plumbing)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_reach.py"


def test_uncalibrated_control_stops_the_benchmark_then_flags_every_output(tmp_path):
    common = [sys.executable, str(BENCH), "--ckpt", "reach", "--episodes", "3", "--workers", "3",
              "--probe-scenes", "5", "--out", str(tmp_path)]
    # the control named here is the confounded model itself: far below the bar
    refused = subprocess.run([*common, "--control", "reach"], capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2, refused.stdout[-2000:] + refused.stderr[-2000:]
    assert "CONTROL BELOW THE 80% BAR" in refused.stdout
    results = json.loads((tmp_path / "reach" / "results.json").read_text())
    assert results["calibration"]["passed"] is False and results["table"] == {}
    ran = subprocess.run([*common, "--control", "reach", "--allow-uncalibrated", "--only", "table",
                          "--interventions", "none", "opg"], capture_output=True, text=True, timeout=600)
    assert ran.returncode == 0, ran.stdout[-2000:] + ran.stderr[-2000:]
    results = json.loads((tmp_path / "reach" / "results.json").read_text())
    assert (tmp_path / "control_reach" / "none" / "episodes.jsonl").is_file()  # the control's cells, shared by models
    opg = results["table"]["opg"]["conflict"]
    assert opg["episodes"] == 3 and set(opg["vs_none"]) >= {"difference", "ci95", "p_value", "significant"}
    assert opg["vs_none"]["only_none"] + opg["vs_none"]["only_this"] <= 3
    assert (tmp_path / "reach" / "table.md").read_text().startswith("**Control below the bar")


DRIVER = BENCH.with_name("bench_confounders.py")


@pytest.mark.train
@pytest.mark.timeout(900)  # four short lerobot-train runs and two server starts; minutes on a loaded machine
def test_confounder_driver_continues_an_unbound_control_then_adopts_every_finished_stage(tmp_path):
    common = [sys.executable, str(DRIVER), "--root", str(tmp_path), "--cells", "size:3", "--once",
              "--train-episodes", "12", "--stage1-steps", "2", "--continue-steps", "2", "--save-every", "2",
              "--max-continuations", "1", "--ft-steps", "2", "--ft-save-every", "1", "--model-step", "1",
              "--arms", "plain", "--episodes", "2", "--workers", "2", "--probe-scenes", "2",
              "--interventions", "none", "opg"]
    cell = tmp_path / "size_s3"
    # a bar no save reaches: stage 1 ends unbound, is continued from its last save, then given up
    first = subprocess.run([*common, "--stages", "stage1", "--until-probe", "1.01"], capture_output=True, text=True,
                           timeout=900)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
    record = json.loads((cell / "cell.json").read_text())
    assert [(s["segment"], s["step"]) for s in record["stage1_saves"]] == [("stage1", 2), ("stage1_cont1", 4)]
    assert json.loads((cell / "stage1_cont1" / "loss.json").read_text())["init_from"]["path"] == \
        str(cell / "stage1" / "saves" / "2")
    assert record["control"] is None and not (cell / "stage1_cont2").exists()
    # the continuation trains on stage 1's own demonstrations, linked rather than written again
    linked = cell / "stage1_cont1" / "dataset" / "cofact_world.json"
    assert linked.stat().st_ino == (cell / "stage1" / "dataset" / "cofact_world.json").stat().st_ino
    assert "dataset: reusing" in (cell / "stage1_cont1.log").read_text()
    trained = (cell / "stage1" / "train.log").stat().st_mtime
    # a bar every save reaches: stage 1 is adopted as it stands, stage 2 stops at its model's save, then the evaluation
    second = subprocess.run([*common, "--until-probe", "0"], capture_output=True, text=True, timeout=900)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert (cell / "stage1" / "train.log").stat().st_mtime == trained and not (cell / "stage1_cont2").exists()
    record = json.loads((cell / "cell.json").read_text())
    assert record["control"]["step"] == 2 and record["init"]["step"] in (2, 4)
    assert (cell / "ft_plain" / "saves" / "1" / "model.safetensors").is_file()
    assert not (cell / "ft_cofact").exists()  # --arms plain
    results = json.loads((cell / "eval" / "plain" / "results.json").read_text())
    assert results["calibration"]["checkpoint"] == str(cell / "stage1" / "saves" / "2")
    for split in ("conflict", "aligned"):
        assert results["table"]["none"][split]["episodes"] == 2
        assert set(results["table"]["opg"][split]["vs_none"]) >= {"difference", "p_value"}
    assert "no_instruction" not in results or not results["no_instruction"]
    diagnosis = json.loads((tmp_path / "diag" / "size_s3" / "diagnosis.json").read_text())
    assert diagnosis["plain"]["episodes"] == 2
    assert diagnosis["plain"]["checkpoint"] == str(cell / "ft_plain" / "saves" / "1")
    # everything done: a third run trains and evaluates nothing
    third = subprocess.run([*common, "--until-probe", "0"], capture_output=True, text=True, timeout=300)
    assert third.returncode == 0 and "size seed 3: evaluated and diagnosed" in third.stdout, third.stdout[-2000:]
    assert "stage 1 in" not in third.stdout and "evaluating" not in third.stdout and "diagnosing" not in third.stdout


def test_the_diagnosis_batches_more_rows_than_a_servers_default_buckets():
    """bench/reach_diagnosis.py runs 6 variants of each episode in one engine batch (2 rows each when guided):
    3 episodes are 36 rows, above the 32 of the engine's default row buckets."""
    from cofact_lab.reach_diagnosis import diagnose, summarise

    d = summarise(diagnose("reach", episodes=3, seed=7))
    groups = [d[k] for k in ("fail", "succeed") if d[k]["episodes"]]
    assert d["episodes"] == 3 and sum(g["episodes"] for g in groups) == 3
    for g in groups:
        first = g["first"]
        assert len(first["perp_ratio_per_step"]) == 10  # one per denoising step
        assert all(0 <= r <= 1 for r in first["perp_ratio_per_step"])
        assert all(0 <= a <= 180 for a in first["angle_deg_per_step"])
        assert set(first["on_target"]) == {"0", "2", "5", "10"}
