"""lerobot-eval on lerobot's own LIBERO env with CofactVLA: `--env.type=cofact_libero` (lerobot's LiberoEnv, its
observation processor, suites and initial states, prepared for the LIBERO this project installs) and a cofact_pi05
checkpoint shaped like lerobot/pi05_libero_finetuned. The hub is its cache: the published tokenizer's id holds the
fixture's tokenizer, laid out as `hf download` leaves it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cofact_server.model.checkpoints.published_fixtures import make_fixture
from cofact_server.model.lerobot_type.processor_cofact_pi05 import PALIGEMMA_TOKENIZER

pytestmark = pytest.mark.libero


def test_the_mirror_holds_the_installed_states_where_lerobot_torch_loads_them(tmp_path, monkeypatch):
    from cofact_sim.libero_setup import package_init_states
    from lerobot_env_cofact_libero.init_states import mirror

    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path))
    root = mirror()
    assert root == tmp_path / "init_files"
    npz = package_init_states() / "libero_goal" / "open_the_middle_drawer_of_the_cabinet.pruned_init.npz"
    legacy = root / "libero_goal" / "open_the_middle_drawer_of_the_cabinet.pruned_init"
    with np.load(npz) as z:
        expected = z["states"]
    loaded = torch.load(legacy, weights_only=False)  # as lerobot.envs.libero.get_task_init_states loads it
    assert isinstance(loaded, np.ndarray) and loaded.shape == expected.shape == (50, expected.shape[1])
    assert np.array_equal(loaded, expected)
    assert (root / npz.relative_to(package_init_states())).resolve() == npz.resolve()  # cofact_sim's file, linked
    stamp = legacy.stat().st_mtime_ns
    mirror()
    assert legacy.stat().st_mtime_ns == stamp  # written once
    assert not list(root.rglob("*.partial"))


@pytest.mark.slow
def test_lerobot_eval_runs_cofact_pi05_on_lerobots_libero_env(tmp_path, lay_out_hub_cache):
    ckpt = make_fixture("pi05_libero_finetuned", tmp_path / "pi05_libero_finetuned")
    lay_out_hub_cache(tmp_path / "hub", PALIGEMMA_TOKENIZER, ckpt / "tokenizer")
    out = tmp_path / "eval"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(tmp_path / "hub"),
           "LIBERO_CONFIG_PATH": str(tmp_path / "libero"), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([str(Path(sys.executable).parent / "lerobot-eval"), "--env.type=cofact_libero",
                           "--env.task=libero_goal", "--env.task_ids=[0]", "--env.episode_length=10",
                           f"--policy.path={ckpt}", "--policy.cofact_mode=opg", "--policy.n_action_steps=10",
                           "--policy.device=cpu", "--eval.batch_size=1", "--eval.n_episodes=1", "--seed=0",
                           f"--output_dir={out}"], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    task = info["per_task"][0]
    assert (task["task_group"], task["task_id"]) == ("libero_goal", 0)
    assert len(task["metrics"]["successes"]) == 1 and isinstance(task["metrics"]["successes"][0], bool)
    assert "libero_goal" in info["per_group"]
    # the run's LIBERO config named the mirror, which lerobot read the task's states from
    config = (tmp_path / "libero" / "config.yaml").read_text()
    assert f"init_states: {tmp_path / 'libero' / 'init_files'}" in config
    assert (tmp_path / "libero" / "init_files" / "libero_goal" / "open_the_middle_drawer_of_the_cabinet.pruned_init").is_file()
