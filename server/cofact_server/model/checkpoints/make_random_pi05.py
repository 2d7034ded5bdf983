"""A full-size pi0.5 with seeded random weights, in lerobot's on-disk format:
`cofact-make-random-pi05 --out DIR [--dtype bfloat16]`.

What lerobot's `PI05Policy.save_pretrained` and its processor factory write (config.json of type
pi05, one model.safetensors holding the dtypes lerobot gives each parameter, the pre/post-processor
files with normalisation statistics, the tokenizer step naming google/paligemma-3b-pt-224), plus a
tokenizer/ with the offline Gemma-style tokenizer, since PaliGemma's own is gated. The weights are
random: it measures memory, load time and latency at 3.35 B parameters, it is not a policy.

The model is never materialised: names, shapes and dtypes come from a meta-device build, and each
tensor is drawn and written in turn (safetensors' save_file would first serialise every tensor,
holding the whole model twice).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from cofact_server.model.checkpoints.loading import (
    POSTPROCESSOR_FILE,
    PREPROCESSOR_FILE,
    TOKENIZER_DIR,
    build_empty_policy,
)
from cofact_server.model.checkpoints.make_tiny import identity_quantile_stats
from cofact_server.model.lerobot_type.processor_cofact_pi05 import PALIGEMMA_TOKENIZER, make_processors
from cofact_server.model.lerobot_type.word_tokenizer import build_gemma_style_tokenizer, save_tokenizer

# lerobot/pi05_base's cameras; LIBERO's state and action sizes.
CAMERAS = ("observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
           "observation.images.right_wrist_0_rgb")
STATE_DIM, ACTION_DIM = 8, 7
SAFETENSORS_DTYPES = {torch.float32: "F32", torch.bfloat16: "BF16", torch.float16: "F16", torch.int64: "I64"}
INIT_STD = 0.02  # transformers' initializer_range for Gemma and SigLIP
GEMMA_STYLE_VOCAB = 800  # the offline tokenizer's size (ids stay far below PaliGemma's 257152 embeddings)


def full_size_config(dtype: str = "float32", image_size: int = 224, cameras=CAMERAS, state_dim: int = STATE_DIM,
                     action_dim: int = ACTION_DIM) -> PI05Config:
    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
    return PI05Config(
        device="cpu", dtype=dtype, image_resolution=(image_size, image_size),
        input_features={**{c: image for c in cameras},
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))})


def random_tensor(name: str, shape: tuple[int, ...], dtype: torch.dtype, generator: torch.Generator) -> torch.Tensor:
    """Gemma/SigLIP-style initialisation: N(0, 0.02) matrices, zero biases, norm scales at identity (SigLIP's
    LayerNorm multiplies by w, Gemma's RMSNorm by 1 + w)."""
    if len(shape) >= 2:
        return torch.randn(shape, generator=generator, dtype=torch.float32).mul_(INIT_STD).to(dtype)
    if name.endswith("bias"):
        return torch.zeros(shape, dtype=dtype)
    identity = 1.0 if ("vision_tower" in name or "multi_modal_projector" in name) else 0.0
    return torch.full(shape, identity, dtype=dtype)


def write_random_safetensors(policy, path: Path, seed: int, progress=None) -> int:
    """Write the policy's state dict (tied tensors once, as lerobot's save does) with random values,
    one tensor at a time. -> bytes written."""
    entries, seen = [], set()
    for name, t in policy.state_dict(keep_vars=True).items():
        if id(t) in seen:
            continue
        seen.add(id(t))
        entries.append((name, tuple(t.shape), t.dtype))
    entries.sort(key=lambda e: e[0])
    header, offset = {}, 0
    for name, shape, dtype in entries:
        size = dtype.itemsize * int(torch.Size(shape).numel())
        header[name] = {"dtype": SAFETENSORS_DTYPES[dtype], "shape": list(shape),
                        "data_offsets": [offset, offset + size]}
        offset += size
    header["__metadata__"] = {"format": "pt"}
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # the format aligns the data to 8 bytes
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for i, (name, shape, dtype) in enumerate(entries):
            gen = torch.Generator().manual_seed(seed * 1_000_003 + i)
            t = random_tensor(name, shape, dtype, gen).contiguous()
            f.write(t.view(torch.uint8).numpy().data if t.numel() else b"")
            if progress:
                progress(i + 1, len(entries), name)
    return 8 + len(blob) + offset


def make_random_pi05(out: str | Path, dtype: str = "float32", seed: int = 0, config: PI05Config | None = None,
                     progress=None) -> Path:
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    config = config or full_size_config(dtype)
    policy = build_empty_policy(config)
    config._save_pretrained(out)  # noqa: SLF001  (lerobot's own config writer)
    write_random_safetensors(policy, out / "model.safetensors", seed, progress)
    dims = config.dimensions() if hasattr(config, "dimensions") else None  # a cofact_pi05 of other dimensions
    tokenizer = build_gemma_style_tokenizer(min(GEMMA_STYLE_VOCAB, dims.vocab_size) if dims else GEMMA_STYLE_VOCAB)
    stats = identity_quantile_stats(config.input_features["observation.state"].shape[0],
                                    config.output_features["action"].shape[0])
    pre, post = make_processors(config, stats, tokenizer)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    _name_tokenizer(out / PREPROCESSOR_FILE, PALIGEMMA_TOKENIZER)
    save_tokenizer(tokenizer, out / TOKENIZER_DIR)
    assert (out / POSTPROCESSOR_FILE).is_file()
    return out


def _name_tokenizer(preprocessor_json: Path, name: str) -> None:
    """lerobot's factory records the tokenizer by name (a tokenizer object passed in is not saved): name it as a
    real pi0.5 checkpoint does, so that without tokenizer/ the checkpoint asks for PaliGemma's."""
    doc = json.loads(preprocessor_json.read_text())
    for step in doc["steps"]:
        if step["registry_name"] == "tokenizer_processor":
            step["config"]["tokenizer_name"] = name
    preprocessor_json.write_text(json.dumps(doc, indent=2) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="cofact-make-random-pi05", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="directory to write (must not exist or be empty)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                        help="storage dtype (bfloat16 keeps lerobot's float32 vision tower and norms)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()

    def progress(i: int, n: int, name: str) -> None:
        if i == n or i % 50 == 0:
            print(f"  {i}/{n} tensors written ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    try:
        path = make_random_pi05(args.out, args.dtype, args.seed, progress=progress)
    except FileExistsError as exc:
        print(f"cofact-make-random-pi05: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    print(f"wrote a full-size random pi0.5 ({args.dtype}) to {path}: {size / 1e9:.2f} GB in "
          f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
