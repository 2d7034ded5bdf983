"""A tiny pi0.5 (same architecture, small dimensions, offline tokenizer): `cofact-make-tiny --out DIR`.

The bundled default checkpoint is made by this command. Its weights are random (seeded): it
exercises every code path of the real model at CPU speed, it is not a trained policy.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature

from cofact_server.model.checkpoints.loading import save_checkpoint
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from cofact_server.model.lerobot_type.processor_cofact_pi05 import make_processors
from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer

TINY_DIMENSIONS = {
    "vlm": {"width": 64, "depth": 4, "mlp_dim": 128, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16},
    "expert": {"width": 32, "depth": 4, "mlp_dim": 64, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16},
    "vision": {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64,
               "patch_size": 16},
    "vocab_size": 512,
}
# openpi's LIBERO observation keys -> the tiny checkpoint's input features.
LIBERO_WIRE_KEYS = {
    "observation/image": "observation.images.image",
    "observation/wrist_image": "observation.images.wrist_image",
    "observation/state": "observation.state",
}
STATE_DIM, ACTION_DIM = 8, 7


# lerobot/pi05_libero_finetuned's inputs: two cameras at 256 x 256 (resized to 224 for the model), its always-empty
# third camera, a 200-token prompt budget; the tiny dimensions with SigLIP's patch 14 (256 tokens per camera).
LIBERO_FINETUNED_CAMERAS = {"observation.images.image": (3, 256, 256), "observation.images.image2": (3, 256, 256),
                            "observation.images.empty_camera_0": (3, 224, 224)}
LIBERO_FINETUNED_SHAPE = {"cameras": LIBERO_FINETUNED_CAMERAS, "tokenizer_max_length": 200, "patch_size": 14,
                          "wire_keys": {}}


def tiny_config(image_size: int = 224, chunk_size: int = 10, state_dim: int = STATE_DIM,
                action_dim: int = ACTION_DIM, device: str = "cpu", cameras: dict[str, tuple] | None = None,
                tokenizer_max_length: int = 48, patch_size: int | None = None,
                wire_keys: dict | None = None) -> CofactPI05Config:
    image = (3, image_size, image_size)
    cameras = cameras or {"observation.images.image": image, "observation.images.wrist_image": image}
    dims = TINY_DIMENSIONS if patch_size is None else {
        **TINY_DIMENSIONS, "vision": {**TINY_DIMENSIONS["vision"], "patch_size": patch_size}}
    return CofactPI05Config(
        model_dimensions=dims,
        device=device,
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        tokenizer_max_length=tokenizer_max_length,
        image_resolution=(image_size, image_size),
        input_features={
            **{key: PolicyFeature(type=FeatureType.VISUAL, shape=shape) for key, shape in cameras.items()},
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        wire_keys=dict(LIBERO_WIRE_KEYS if wire_keys is None else wire_keys),
    )


def identity_quantile_stats(state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM) -> dict:
    """Quantile statistics that map [-1, 1] onto itself (pi0.5 normalises state and action by quantiles)."""
    def stats(d: int) -> dict[str, torch.Tensor]:
        ones = torch.ones(d)
        return {"q01": -ones, "q99": ones, "min": -ones, "max": ones, "mean": 0 * ones, "std": ones}
    return {"observation.state": stats(state_dim), "action": stats(action_dim)}


def make_tiny_checkpoint(out: str | Path, seed: int = 0, **config_kwargs) -> Path:
    torch.manual_seed(seed)
    config = tiny_config(**config_kwargs)
    policy = CofactPI05Policy(config)
    tokenizer = build_tokenizer(TINY_DIMENSIONS["vocab_size"])
    pre, post = make_processors(config, identity_quantile_stats(
        config.input_features["observation.state"].shape[0], config.output_features["action"].shape[0]), tokenizer)
    return save_checkpoint(policy, pre, post, tokenizer, out)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Create a tiny pi0.5 checkpoint (random weights) for tests and demos.")
    parser.add_argument("--out", required=True, type=Path, help="directory to write the checkpoint to")
    parser.add_argument("--seed", type=int, default=0, help="weight initialisation seed")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--chunk-size", type=int, default=10)
    args = parser.parse_args(argv)
    path = make_tiny_checkpoint(args.out, seed=args.seed, image_size=args.image_size, chunk_size=args.chunk_size)
    n = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    print(f"wrote tiny pi0.5 checkpoint to {path} ({n / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
