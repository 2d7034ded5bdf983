"""Checkpoint save/load: verified, never a silently random model."""

import json
import shutil

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from cofact_server.model.checkpoints.loading import BUNDLED_TINY, build_policy, load_policy
from cofact_server.model.checkpoints.make_tiny import make_tiny_checkpoint
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.lerobot_type.locate import CheckpointError
from cofact_server.model.method.ccr import default_ccr_layers, default_ccr_top_k
from cofact_server.model.params import CofactParams


@pytest.fixture(scope="module")
def fresh_tiny(tmp_path_factory):
    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", seed=123)


def test_round_trip_reproduces_weights_and_actions(fresh_tiny, tmp_path, make_observations):
    a = load_policy(fresh_tiny, device="cpu")
    copy = tmp_path / "copy"
    shutil.copytree(fresh_tiny, copy)
    b = load_policy(copy, device="cpu")
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    obs = make_observations(CofactPI05(a), 2)
    params = [CofactParams(seed=3), CofactParams(mode="cfg", seed=4)]
    torch.testing.assert_close(torch.as_tensor(CofactPI05(a).predict(obs, params)),
                               torch.as_tensor(CofactPI05(b).predict(obs, params)))


def test_seed_decides_the_weights(fresh_tiny):
    bundled = load_policy(BUNDLED_TINY, device="cpu").policy.state_dict()
    other = load_policy(fresh_tiny, device="cpu").policy.state_dict()
    key = "model.action_out_proj.weight"
    assert not torch.equal(bundled[key], other[key])


def test_missing_weights_is_a_clear_error(fresh_tiny, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(fresh_tiny, broken)
    (broken / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors is missing"):
        load_policy(broken, device="cpu")


def test_corrupted_weights_is_a_clear_error(fresh_tiny, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(fresh_tiny, broken)
    data = (broken / "model.safetensors").read_bytes()
    (broken / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cannot be read as safetensors"):
        load_policy(broken, device="cpu")


def test_mismatched_dimensions_are_a_clear_error(fresh_tiny, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(fresh_tiny, broken)
    cfg = json.loads((broken / "config.json").read_text())
    cfg["model_dimensions"]["vlm"]["mlp_dim"] = 96
    (broken / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match the configured model"):
        load_policy(broken, device="cpu")


@pytest.mark.slow
def test_checkpoint_without_dimensions_does_not_load_tiny_weights(fresh_tiny, tmp_path):
    # a tiny checkpoint relabelled as stock pi05 would build the full-size model: refuse, do not run it
    broken = tmp_path / "broken"
    shutil.copytree(fresh_tiny, broken)
    cfg = json.loads((broken / "config.json").read_text())
    cfg["type"] = "cofact_pi05"
    cfg["model_dimensions"] = None
    (broken / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="do not match"):
        load_policy(broken, device="cpu")


def test_not_a_checkpoint_directory(tmp_path):
    with pytest.raises(CheckpointError, match="no config.json"):
        load_policy(tmp_path, device="cpu")
    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(CheckpointError, match="not pi0.5"):
        load_policy(tmp_path, device="cpu")


def test_bundled_tiny_checkpoint_is_small_and_loads():
    size = sum(f.stat().st_size for f in BUNDLED_TINY.rglob("*") if f.is_file())
    assert size < 4e6
    engine = CofactPI05(load_policy(device="cpu"))
    assert engine.ccr.layers == (3,)  # the paper's 15, 16 of 18 at the same relative depth of 4 layers
    assert engine.ccr.top_k == 16  # the tiny checkpoint's config sets it; only None means "scaled"


def test_bundled_reach_checkpoint_is_trained_for_the_reaching_world():
    import json

    from cofact_server.model.checkpoints.loading import BUNDLED

    loaded = load_policy("reach", device="cpu")
    assert loaded.path == BUNDLED["reach"]
    assert loaded.policy.config.type == "cofact_pi05" and tuple(loaded.policy.config.image_resolution) == (64, 64)
    record = json.loads((BUNDLED["reach"] / "cofact_world.json").read_text())
    assert record["world"]["action_space"] == "position" and record["steps"] > 0 and record["train_ccr"]


def test_full_size_pi05_builds_with_the_real_dimensions_on_meta():
    cfg = PI05Config(device="cpu",
                     input_features={"observation.images.base_0_rgb": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
                                     "observation.state": PolicyFeature(FeatureType.STATE, (8,))},
                     output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))})
    cfg.device = "meta"  # lerobot's config validation does not know meta; the model only needs shapes
    with torch.device("meta"):
        policy = build_policy(cfg)
    pg = policy.model.paligemma_with_expert
    text, vision = pg.paligemma.config.text_config, pg.paligemma.config.vision_config
    assert (text.hidden_size, text.num_hidden_layers, text.num_key_value_heads, text.head_dim) == (2048, 18, 1, 256)
    assert (pg.gemma_expert.config.hidden_size, pg.gemma_expert.config.num_hidden_layers) == (1024, 18)
    assert (vision.hidden_size, vision.num_hidden_layers, vision.patch_size) == (1152, 27, 14)  # SigLIP-So400m
    # pi0.5 never decodes text: the two lm_heads are not used at inference
    used = sum(p.numel() for n, p in policy.named_parameters() if "lm_head" not in n)
    assert 3.3e9 < used < 3.4e9
    assert default_ccr_layers(text.num_hidden_layers) == (15, 16)
    assert default_ccr_top_k(text.head_dim) == 16


def test_ccr_footprint_scales_with_depth_and_head_dim():
    assert default_ccr_layers(4) == (3,)
    assert default_ccr_layers(9) == (7, 8)
    assert default_ccr_layers(36) == (31, 33)  # two layers, still short of the end
    assert [default_ccr_top_k(d) for d in (16, 64, 128, 256, 512)] == [1, 4, 8, 16, 32]


def test_missing_tensor_is_a_clear_error(fresh_tiny, tmp_path):
    from safetensors.torch import load_file, save_file

    broken = tmp_path / "broken"
    shutil.copytree(fresh_tiny, broken)
    state = load_file(str(broken / "model.safetensors"))
    del state["model.action_out_proj.weight"]
    save_file(state, str(broken / "model.safetensors"))
    with pytest.raises(CheckpointError, match="1 missing"):
        load_policy(broken, device="cpu")
