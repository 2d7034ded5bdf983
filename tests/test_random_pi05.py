"""cofact-make-random-pi05's writer (lerobot's on-disk format, one tensor at a time) and loading weights saved in
openpi's naming. The full-size run is bench/bench_fullsize.py; here the same code writes small dimensions."""

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from cofact_server.model.checkpoints.loading import build_empty_policy, load_policy
from cofact_server.model.checkpoints.make_random_pi05 import full_size_config, make_random_pi05
from cofact_server.model.checkpoints.make_tiny import make_tiny_checkpoint, tiny_config
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.params import CofactParams


@pytest.fixture(scope="module")
def random_small(tmp_path_factory):
    config = tiny_config()
    config.dtype = "bfloat16"
    return make_random_pi05(tmp_path_factory.mktemp("random") / "ckpt", seed=3, config=config)


def test_written_file_is_lerobots_layout_and_dtypes(random_small):
    config = tiny_config()
    config.dtype = "bfloat16"
    expected = {k: v for k, v in build_empty_policy(config).state_dict().items()}
    with safe_open(str(random_small / "model.safetensors"), "pt") as f:
        names = set(f.keys())
        dtypes = {k: f.get_slice(k).get_dtype() for k in names}
        shapes = {k: tuple(f.get_slice(k).get_shape()) for k in names}
    assert names == set(expected)
    assert all(shapes[k] == tuple(expected[k].shape) for k in names)
    # lerobot's bfloat16 model keeps the vision tower and the norms in float32: the file holds both
    assert dtypes["model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight"] == "F32"
    assert dtypes["model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight"] == "BF16"
    assert dtypes["model.action_out_proj.weight"] == "F32"  # built after lerobot's cast, so it stays float32
    pre = json.loads((random_small / "policy_preprocessor.json").read_text())
    tok_step = next(s for s in pre["steps"] if s["registry_name"] == "tokenizer_processor")
    assert tok_step["config"]["tokenizer_name"] == "google/paligemma-3b-pt-224"  # as lerobot's factory writes it
    assert (random_small / "tokenizer" / "tokenizer.json").is_file()


def test_seeded_values_are_sane_and_reproducible(random_small, tmp_path):
    again = make_random_pi05(tmp_path / "again", seed=3, config=_bf16_tiny())
    a, b = load_file(str(random_small / "model.safetensors")), load_file(str(again / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    w = a["model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight"].float()
    assert abs(w.std().item() - 0.02) < 0.002 and abs(w.mean().item()) < 1e-3
    assert not a["model.action_in_proj.bias"].any()
    assert (a["model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight"] == 1).all()


def _bf16_tiny():
    config = tiny_config()
    config.dtype = "bfloat16"
    return config


def test_random_checkpoint_serves_with_its_gemma_style_tokenizer(random_small):
    loaded = load_policy(random_small, device="cpu", dtype="float32")
    assert type(loaded.tokenizer).__name__ == "GemmaTokenizer" and "tokenizer/" in loaded.tokenizer_source
    engine = CofactPI05(loaded)
    rng = np.random.default_rng(0)
    obs = {k: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for k in engine.image_keys}
    obs.update({"observation.state": rng.uniform(-1, 1, 8).astype(np.float32), "task": "open the top drawer."})
    batch = engine.prepare([obs])
    pieces = loaded.tokenizer.convert_ids_to_tokens(batch.tokens[0][batch.task_masks[0]].tolist())
    masked_text = "".join(pieces).replace("▁", " ")
    assert masked_text.rstrip(",") == " open the top drawer."  # the first piece carries the scaffold's space
    actions = engine.predict([obs], [CofactParams(seed=1)])
    assert actions.shape == (1, 10, 7) and np.isfinite(actions).all()


def test_refuses_to_overwrite(random_small):
    with pytest.raises(FileExistsError):
        make_random_pi05(random_small, config=_bf16_tiny())


def test_full_size_config_is_lerobots_pi05_at_its_real_size():
    config = full_size_config()
    assert config.type == "pi05" and config.paligemma_variant == "gemma_2b"
    assert list(config.image_features) == ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
                                           "observation.images.right_wrist_0_rgb"]


def test_weights_in_openpis_naming_load_as_lerobot_loads_them(tmp_path):
    """openpi's PyTorch conversion: no "model." prefix, action_time_mlp_* for the time MLP, and no token
    embedding (lerobot fills it from lm_head)."""
    original = make_tiny_checkpoint(tmp_path / "lerobot")
    openpi = tmp_path / "openpi"
    shutil.copytree(original, openpi)
    state = load_file(str(original / "model.safetensors"))
    renamed = {}
    for key, value in state.items():
        if key.endswith("language_model.embed_tokens.weight"):
            continue
        key = key.removeprefix("model.").replace("time_mlp_in.", "action_time_mlp_in.")
        renamed[key.replace("time_mlp_out.", "action_time_mlp_out.")] = value
    save_file(renamed, str(openpi / "model.safetensors"))
    a = load_policy(original, device="cpu").policy.state_dict()
    b = load_policy(openpi, device="cpu").policy.state_dict()
    embed = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    lm_head = "model.paligemma_with_expert.paligemma.lm_head.weight"
    assert torch.equal(b[embed], a[lm_head])  # lerobot's rule: the embedding comes from lm_head
    assert all(torch.equal(a[k], b[k]) for k in a if k != embed)
