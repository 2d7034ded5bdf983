"""The bfloat16-vs-float32 action gap: the same checkpoint, observations, seeds and parameters, loaded once in each
dtype, per mode; the gap is max |a_bf16 - a_fp32| / max |a_fp32| over the batch's action chunks.

    python bench/bench_bf16_gap.py [--ckpt tiny] [--device cpu] [--batch 4]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from cofact_server.model.checkpoints.loading import load_policy
from cofact_server.model.checkpoints.rotary import keep_rotary_float32, rotary_modules
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.params import CofactParams

MODES = {"none": CofactParams("none", 0.0, 0.0), "opg": CofactParams("opg", 2.0, 0.0),
         "opg+ccr": CofactParams("opg", 2.0, 0.15)}
TASKS = ["put the red cube on the plate", "pick up the black bowl between the plate and the ramekin and place it "
         "on the plate", "open the top drawer", "turn on the stove and put the moka pot on it"]


def observations(engine: CofactPI05, n: int, seed: int = 0) -> list[dict]:
    """n observations with random uint8 images for every camera of the checkpoint, random state, varied prompts."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs = {k: rng.integers(0, 256, (*engine.config.image_features[k].shape[1:], 3), dtype=np.uint8)
               for k in engine.image_keys}
        obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
        obs["task"] = TASKS[i % len(TASKS)]
        out.append(obs)
    return out


def relative_gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def bfloat16_rotary_tables(model: torch.nn.Module) -> None:
    """The rotary tables as lerobot's bfloat16 cast leaves them (rounded to bfloat16), for the comparison."""
    for _, module in rotary_modules(model):
        for name in ("inv_freq", "original_inv_freq"):
            setattr(module, name, getattr(module, name).to(torch.bfloat16))


def bf16_gaps(ckpt: str | None, device: str, batch: int) -> dict[str, dict[str, float]]:
    """{mode: {"bfloat16 rotary": gap, "float32 rotary": gap, "rotary alone": gap}}: bfloat16 against float32 on
    `ckpt` with the rotary tables as lerobot casts them and as the load keeps them, and the move the bfloat16 table
    alone makes in the bfloat16 model."""
    fp32 = CofactPI05(load_policy(ckpt, device=device, dtype="float32"))
    bf16 = CofactPI05(load_policy(ckpt, device=device, dtype="bfloat16"))
    obs = observations(fp32, batch)
    gaps: dict[str, dict[str, float]] = {}
    for mode, p in MODES.items():
        params = [CofactParams(p.mode, p.gamma, p.beta, seed=i) for i in range(batch)]
        gaps[mode] = {"float32 rotary": relative_gap(bf16.predict(obs, params), fp32.predict(obs, params))}
    kept = bf16.predict(obs, [CofactParams("none", 0.0, 0.0, seed=i) for i in range(batch)])
    bfloat16_rotary_tables(bf16.model)
    for mode, p in MODES.items():
        params = [CofactParams(p.mode, p.gamma, p.beta, seed=i) for i in range(batch)]
        gaps[mode]["bfloat16 rotary"] = relative_gap(bf16.predict(obs, params), fp32.predict(obs, params))
    gaps["none"]["rotary alone"] = relative_gap(
        bf16.predict(obs, [CofactParams("none", 0.0, 0.0, seed=i) for i in range(batch)]), kept)
    keep_rotary_float32(bf16.model)
    return gaps


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", default=None, help="checkpoint (default: the bundled tiny one)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    gaps = bf16_gaps(args.ckpt, args.device, args.batch)
    print(f"bfloat16 vs float32 on {args.ckpt or 'tiny'} ({args.device}, B = {args.batch}), max|diff|/max|a| of "
          "the float32 actions:")
    print(f"{'mode':>8} {'bf16 rotary (lerobot)':>22} {'fp32 rotary (kept)':>19}")
    for mode, g in gaps.items():
        print(f"{mode:>8} {g['bfloat16 rotary']:22.2e} {g['float32 rotary']:19.2e}")
    print(f"the bfloat16 rotary table alone moves the bfloat16 model's mode-none actions by "
          f"{gaps['none']['rotary alone']:.2e}")
    return gaps


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
