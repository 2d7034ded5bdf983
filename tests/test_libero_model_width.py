"""cofact-train-libero --width: the default is the bundled libero-object model; a wider one is a valid cofact_pi05
whose every part grows and whose training forward runs on the recording's features through lerobot's processor."""

import json

import torch

from cofact_lab.libero_train import model_dimensions
from cofact_server.model.checkpoints.loading import BUNDLED
from cofact_server.model.checkpoints.make_tiny import tiny_config
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from conftest import libero_training_batch

torch.set_num_threads(1)
PARTS = ("vision_tower", "language_model", "gemma_expert")


def test_the_default_width_is_the_bundled_libero_object_model():
    bundled = json.loads((BUNDLED["libero-object"] / "config.json").read_text())["model_dimensions"]
    assert model_dimensions(16, 128) == bundled
    assert model_dimensions(12, 128)["vision"]["patch_size"] == 12


def _policy(width):
    config = tiny_config(image_size=32)
    config.model_dimensions = model_dimensions(16, width)
    config.tokenizer_max_length = 40
    torch.manual_seed(0)
    return CofactPI05Policy(config)


def _size(policy, part):
    (module,) = [m for name, m in policy.named_modules() if name.endswith(part)]
    return sum(p.numel() for p in module.parameters())


def test_a_wider_model_is_a_valid_cofact_pi05_whose_every_part_grows_and_trains():
    dims = model_dimensions(16, 256)
    assert (dims["vlm"]["width"], dims["expert"]["width"], dims["vision"]["hidden_size"]) == (256, 128, 128)
    assert dims["vlm"]["head_dim"] == dims["expert"]["head_dim"] == 32  # the expert attends to the VLM's cache
    narrow, wide = _policy(128), _policy(256)
    for part in PARTS:
        assert _size(wide, part) > 2 * _size(narrow, part), part
    batch = libero_training_batch(wide.config, 2)
    wide.train()
    loss, _ = wide.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and wide.model.action_out_proj.weight.grad.abs().sum() > 0
