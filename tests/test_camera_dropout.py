"""camera_dropout (cofact-train-libero --camera-dropout): the samples it draws are trained without their cameras
(masked out of attention, so no gradient reaches the vision tower from them); the others see them as before."""

import pytest
import torch

from cofact_lab.libero_train import model_dimensions
from cofact_server.model.checkpoints.make_tiny import tiny_config
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from conftest import libero_training_batch

torch.set_num_threads(1)


def _vision_grad_after_a_step(camera_dropout: float) -> tuple[float, dict]:
    config = tiny_config(image_size=32)
    config.model_dimensions = model_dimensions(16, 128)
    config.tokenizer_max_length = 40
    config.train_ccr, config.language_dropout, config.camera_dropout = False, 0.0, camera_dropout
    torch.manual_seed(0)
    policy = CofactPI05Policy(config)
    batch = libero_training_batch(config, 4)
    policy.train()
    loss, info = policy.forward(batch)
    loss.backward()
    vision = [m for name, m in policy.named_modules() if name.endswith("vision_tower")][0]
    return sum(float(p.grad.abs().sum()) for p in vision.parameters() if p.grad is not None), info


def test_samples_without_their_cameras_send_no_gradient_to_the_vision_tower():
    seen, info = _vision_grad_after_a_step(1e-6)  # the dropout path, drawing no sample
    assert info["cameras_dropped"] == 0.0 and seen > 0
    blind, info = _vision_grad_after_a_step(0.9999)
    assert info["cameras_dropped"] == 1.0 and blind == 0.0
    with pytest.raises(ValueError, match=r"camera_dropout must be in \[0, 1\)"):
        CofactPI05Config(camera_dropout=1.0)
