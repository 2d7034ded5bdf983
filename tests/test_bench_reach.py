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
