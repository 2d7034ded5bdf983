"""Tiny checkpoints shaped exactly like lerobot's published pi0.5 ones, for tests of what serving them takes:
`python -m cofact_server.model.checkpoints.published_fixtures --out DIR`.

Each copies its repository's config.json and processor JSON fields (lerobot 0.6.1; the hub's documents): feature
names and shapes, empty_cameras, the normalisation modes and their statistics or their absence, chunk_size and
n_action_steps, the tokenizer step naming google/paligemma-3b-pt-224 with its length. What differs: the type is
cofact_pi05 with tiny model_dimensions (lerobot's pi05 type has no small sizes) and random weights, and a
tokenizer/ (the offline word-level one) stands in for PaliGemma's gated tokenizer.

- pi05_libero_finetuned: observation.images.image, observation.images.image2 [3, 256, 256], empty_camera_0
  [3, 224, 224] (empty_cameras 1); state 8, action 7; MEAN_STD for both, with statistics; chunk 50.
- pi05_base: base_0_rgb, left_wrist_0_rgb, right_wrist_0_rgb [3, 224, 224]; state and action 32; QUANTILES, and no
  statistics at all (its normaliser steps list no features and have no state file: lerobot/pi05_base discussion 7).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature

from cofact_server.model.checkpoints.loading import POSTPROCESSOR_FILE, save_checkpoint
from cofact_server.model.checkpoints.make_tiny import TINY_DIMENSIONS
from cofact_server.model.checkpoints.prompt_tokenizer import PREPROCESSOR_FILE, TOKENIZER_STEPS
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from cofact_server.model.lerobot_type.processor_cofact_pi05 import PALIGEMMA_TOKENIZER, make_processors
from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer

TOKENIZER_LENGTH, CHUNK = 200, 50


def _image(side: int) -> PolicyFeature:
    return PolicyFeature(type=FeatureType.VISUAL, shape=(3, side, side))


def libero_finetuned_config() -> CofactPI05Config:
    return CofactPI05Config(
        model_dimensions=TINY_DIMENSIONS, device="cpu", chunk_size=CHUNK, n_action_steps=CHUNK,
        tokenizer_max_length=TOKENIZER_LENGTH, empty_cameras=1,
        normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD,
                               "ACTION": NormalizationMode.MEAN_STD},
        input_features={"observation.images.image": _image(256), "observation.images.image2": _image(256),
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})


def base_config() -> CofactPI05Config:
    cameras = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
    return CofactPI05Config(
        model_dimensions=TINY_DIMENSIONS, device="cpu", chunk_size=CHUNK, n_action_steps=CHUNK,
        tokenizer_max_length=TOKENIZER_LENGTH,
        input_features={**{f"observation.images.{c}": _image(224) for c in cameras},
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(32,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))})


def mean_std_stats(state_dim: int, action_dim: int) -> dict:
    def stats(d: int, scale: float) -> dict[str, torch.Tensor]:
        return {"mean": torch.zeros(d), "std": torch.full((d,), scale)}
    return {"observation.state": stats(state_dim, 0.5), "action": stats(action_dim, 0.25)}


def _as_published(directory: Path, without_stats: bool) -> None:
    """The processor JSON as lerobot's pi0.5 writes it: the tokenizer step naming PaliGemma's tokenizer; for a
    checkpoint without statistics, normaliser steps with no features and no state file."""
    pre = json.loads((directory / PREPROCESSOR_FILE).read_text())
    for step in pre["steps"]:
        if step["registry_name"] in TOKENIZER_STEPS:
            step["registry_name"] = "tokenizer_processor"
            step["config"].pop("vocab_size", None)
            step["config"]["tokenizer_name"] = PALIGEMMA_TOKENIZER
    for name, doc in ((PREPROCESSOR_FILE, pre), (POSTPROCESSOR_FILE, json.loads((directory / POSTPROCESSOR_FILE)
                                                                                   .read_text()))):
        if without_stats:
            for step in doc["steps"]:
                if step["registry_name"] in ("normalizer_processor", "unnormalizer_processor"):
                    step["config"]["features"] = {}
                    if (directory / step.pop("state_file", "-")).is_file():
                        (directory / step.get("state_file", "")).unlink(missing_ok=True)
        (directory / name).write_text(json.dumps(doc, indent=2))
    for leftover in directory.glob("*normalizer_processor.safetensors") if without_stats else ():
        leftover.unlink()


def make_fixture(name: str, out: str | Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    config = {"pi05_libero_finetuned": libero_finetuned_config, "pi05_base": base_config}[name]()
    policy = CofactPI05Policy(config)  # validate_features adds empty_camera_0, as lerobot does
    tokenizer = build_tokenizer(TINY_DIMENSIONS["vocab_size"])
    stats = None if name == "pi05_base" else mean_std_stats(8, 7)
    pre, post = make_processors(config, stats, tokenizer)
    out = save_checkpoint(policy, pre, post, tokenizer, out)
    _as_published(out, without_stats=stats is None)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="writes OUT/pi05_libero_finetuned and OUT/pi05_base")
    args = p.parse_args(argv)
    for name in ("pi05_libero_finetuned", "pi05_base"):
        print(f"wrote {make_fixture(name, args.out / name)}")


if __name__ == "__main__":
    main()
