"""LIBERO episodes as Ray tasks on a local Ray instance: same log and summary; a killed worker loses nothing."""

import json
import signal
import subprocess
import sys
import time

import psutil
import pytest

pytestmark = pytest.mark.ray


def episode_task_processes():
    return [p for p in psutil.process_iter(["cmdline"])
            if any("ray::_episode_as_ray_task" in part for part in (p.info["cmdline"] or []))]


def test_ray_runs_episodes_and_survives_a_killed_worker(server, tmp_path):
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "goal", "--tasks", "0,1", "--episodes", "2",
           "--max-steps", "10", "--port", str(server.port), "--out", str(out), "--ray", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    deadline = time.monotonic() + 180
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        running = episode_task_processes()
        if running:
            time.sleep(1.0)  # let it get into its episode
            running = episode_task_processes()
            if running:
                running[0].send_signal(signal.SIGKILL)
                killed = running[0].pid
        time.sleep(0.2)
    output, _ = proc.communicate(timeout=300)
    assert killed is not None, "no Ray episode task was seen running"
    assert proc.returncode == 0, output[-3000:]
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    keys = sorted((r["task_id"], r["episode"]) for r in records)
    assert keys == [(0, 0), (0, 1), (1, 0), (1, 1)]  # each once: the killed task was retried, not lost or doubled
    assert all(r["status"] in ("success", "failure") for r in records)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["conditions"]["none"]["episodes"] == 4
