"""CofactVLA inside lerobot's own tools: a cofact_pi05 checkpoint's cofact_mode/gamma/beta act in lerobot's
select_action/predict_action_chunk, the reach world is a lerobot env (lerobot_env_cofact_reach), and lerobot-eval
runs them; a plain pi05 checkpoint becomes a cofact_pi05 one with one command."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cofact_server.model.checkpoints.loading import BUNDLED

REACH = str(BUNDLED["reach"])


def lerobot_policy(directory, *overrides):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    config = PreTrainedConfig.from_pretrained(directory, cli_overrides=list(overrides))
    pre, post = make_pre_post_processors(config, pretrained_path=directory)
    return pre, post, get_policy_class(config.type).from_pretrained(directory, config=config)


def reach_batch(pre, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return pre({"observation.image": torch.rand(b, 3, 64, 64, generator=g),
                "observation.state": torch.rand(b, 2, generator=g),
                "task": ["move to the red object", "move to the blue object"][:b]})


def test_the_configs_mode_acts_in_lerobots_predict_action_chunk():
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    pre, _, policy = lerobot_policy(REACH, "--cofact_mode=none", "--cofact_beta=0")
    batch = reach_batch(pre)
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(1))
    stock = PI05Policy.predict_action_chunk(policy, batch, noise=noise)  # lerobot's own pi0.5 inference
    assert torch.allclose(policy.predict_action_chunk(batch, noise=noise), stock, atol=1e-5)
    torch.manual_seed(3)  # and the noise is drawn as lerobot draws it
    ours = policy.predict_action_chunk(batch)
    torch.manual_seed(3)
    assert torch.allclose(ours, PI05Policy.predict_action_chunk(policy, batch), atol=1e-5)
    policy.config.cofact_mode = "opg"
    guided = policy.predict_action_chunk(batch, noise=noise)
    assert guided.shape == stock.shape and (guided - stock).abs().max() > 1e-3
    policy.reset()
    assert policy.select_action(batch).shape == (2, 2)  # lerobot's queue over our chunks


def test_an_unknown_cofact_mode_is_refused_by_lerobots_parser(capsys):
    from lerobot.configs import PreTrainedConfig

    with pytest.raises(SystemExit) as exc:
        PreTrainedConfig.from_pretrained(REACH, cli_overrides=["--cofact_mode=bogus"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--cofact_mode" in err and "'bogus'" in err and "'opg'" in err


def test_a_bad_gamma_is_named():
    from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config

    with pytest.raises(ValueError, match="cofact_gamma"):
        CofactPI05Config(cofact_gamma=-1.0)


def lerobot_eval(tmp_path, *args):
    out = tmp_path / "eval"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([str(Path(sys.executable).parent / "lerobot-eval"), *args, "--policy.device=cpu",
                           "--eval.batch_size=1", "--eval.n_episodes=1", "--seed=0", f"--output_dir={out}"],
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "eval_info.json").read_text())


@pytest.mark.slow
def test_lerobot_eval_runs_cofact_pi05_on_the_reach_env(tmp_path):
    info = lerobot_eval(tmp_path, "--env.type=cofact_reach", f"--policy.path={REACH}", "--policy.cofact_mode=opg",
                        "--policy.n_action_steps=5")
    metrics = info["per_task"][0]["metrics"]
    assert info["per_task"][0]["task_group"] == "cofact_reach" and len(metrics["successes"]) == 1
    assert isinstance(metrics["successes"][0], bool)


def test_the_reach_env_meets_cofact_client_reachs_scenes():
    from cofact_sim import reach_world as rw
    from cofact_sim.reach_env import ReachEnvironment
    from cofact_sim.simulator import EpisodeSpec
    from lerobot_env_cofact_reach import CofactReachEnv, ReachGymEnv

    config = CofactReachEnv(split="conflict")
    assert config.features["pixels"].shape == (64, 64, 3)
    world = config._world()
    env = ReachGymEnv(world, "conflict", scene_seed=7)
    obs, _ = env.reset(seed=3)

    class Meta:
        image_resolution, image_keys, state_dim, state_key, prompt_key = (64, 64), ["img"], 2, "s", "p"

    client_env = ReachEnvironment(world, EpisodeSpec("conflict", 0, 3), Meta(), seed=7)
    assert env.task_description == client_env.prompt
    assert (obs["agent_pos"] == client_env.observation()["s"]).all()
    for _ in range(world.max_steps - 1):
        *_, truncated, info = env.step(env.scene.target_object.position)
        assert not truncated and info["is_success"] is False  # lerobot-eval counts a success at any step
    *_, truncated, info = env.step(env.scene.target_object.position)
    assert truncated and info["is_success"] is rw.success(env.scene, world) is True
    with pytest.raises(ValueError, match="env.split"):
        CofactReachEnv(split="nope")


def test_a_pi05_checkpoint_becomes_a_cofact_pi05_one_with_one_command(tmp_path, capsys):
    from lerobot.configs import PreTrainedConfig

    from cofact_server.model.checkpoints import as_cofact
    from cofact_server.model.checkpoints.make_random_pi05 import full_size_config
    from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config

    src = tmp_path / "pi05"
    src.mkdir()
    full_size_config()._save_pretrained(src)  # lerobot's own config.json of a pi05 checkpoint
    (src / "model.safetensors").write_bytes(b"weights")
    as_cofact.main([str(src), str(tmp_path / "cofact"), "--mode", "cfg", "--gamma", "1.5"])
    config = PreTrainedConfig.from_pretrained(str(tmp_path / "cofact"))
    assert isinstance(config, CofactPI05Config) and (config.cofact_mode, config.cofact_gamma) == ("cfg", 1.5)
    assert config.input_features == PreTrainedConfig.from_pretrained(str(src)).input_features
    assert (tmp_path / "cofact" / "model.safetensors").resolve() == (src / "model.safetensors").resolve()
    for argv, message in (([str(tmp_path / "cofact"), str(tmp_path / "again")], "only a 'pi05' checkpoint"),
                          ([str(src), str(tmp_path / "x"), "--mode", "bogus"], "cofact_mode"),
                          (["nobody/nothing", str(tmp_path / "y")], "nobody/nothing")):
        with pytest.raises(SystemExit) as exc:
            as_cofact.main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and message in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_fine_tuning_from_a_base_checkpoint_that_is_not_there_is_one_line_at_once(tmp_path):
    """docs/piper.md's fine-tune from lerobot/pi05_base, offline and not cached: lerobot built the full-size model
    (minutes), returned it with random weights and failed on policy_preprocessor.json with a traceback. Now one line
    before any model is built, exit 2; so for a local folder without its weights."""
    from cofact_lab.reach_dataset import write_reach_dataset
    from cofact_sim.reach_world import WorldConfig

    write_reach_dataset(tmp_path / "data", 1, WorldConfig(image_size=32), progress=False, frames_per_episode=4)
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(tmp_path / "empty_cache")}
    for base, expected in (
            ("lerobot/pi05_base", f"lerobot/pi05_base: not in the hub cache ({tmp_path / 'empty_cache'}) and "
                                  "HF_HUB_OFFLINE is set; download it where there is network (`hf download "
                                  "lerobot/pi05_base`)"),
            (str(tmp_path / "half"), f"{tmp_path / 'half'}: model.safetensors, policy_preprocessor.json, "
                                     f"policy_postprocessor.json missing in {tmp_path / 'half'}")):
        done = subprocess.run([str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=cofact_pi05",
                               f"--policy.pretrained_path={base}", "--dataset.repo_id=local/cofact_reach",
                               f"--dataset.root={tmp_path / 'data'}", "--steps=1", "--policy.device=cpu",
                               "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
                               f"--output_dir={tmp_path / 'train'}"], env=env, capture_output=True, text=True,
                              timeout=600)
        last = done.stderr.strip().splitlines()[-1]
        assert done.returncode == 2 and last.startswith(f"lerobot-train: {expected}"), done.stderr[-3000:]
        assert "Traceback" not in done.stderr and "Returning model without loading" not in done.stdout
