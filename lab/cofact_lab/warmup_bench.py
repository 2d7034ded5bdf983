"""The server's full warm-up (every row bucket x prompt bucket, what --compile, --cuda-graphs and CUDA get) on a
checkpoint: the shapes it covers, its time, and the shapes a mix of prompt lengths and batch sizes meets after it
(each would be a compile or a capture while serving).

    python bench/bench_warmup.py [--ckpt tiny] [--libero-finetuned-shape] [--max-batch 16] [--device cpu]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from cofact_lab.gpu_check import MODES, TASKS, observations, seeded
from cofact_server.model.checkpoints.key_maps import default_key_map
from cofact_server.model.checkpoints.loading import load_policy  # noqa: E402
from cofact_server.model.engine.cofact_pi05 import CofactPI05  # noqa: E402
from cofact_server.model.engine.options import EngineOptions  # noqa: E402
from cofact_server.model.engine.prefix_layout import prompt_buckets  # noqa: E402
from cofact_server.model.params import CofactParams  # noqa: E402
from cofact_server.serving.schema import InputSpec  # noqa: E402
from cofact_server.serving.worker import PolicyWorker  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", default=None)
    parser.add_argument("--libero-finetuned-shape", action="store_true",
                        help="a tiny random checkpoint with pi05_libero_finetuned's inputs (200 tokens, 3 cameras)")
    parser.add_argument("--max-batch", type=int, default=16)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.libero_finetuned_shape:
        from cofact_server.model.checkpoints.make_tiny import LIBERO_FINETUNED_SHAPE, make_tiny_checkpoint

        args.ckpt = str(make_tiny_checkpoint(Path(tempfile.mkdtemp(prefix="pi05_libero_shaped_")) / "ckpt",
                                             **LIBERO_FINETUNED_SHAPE))
    engine = CofactPI05(load_policy(args.ckpt, device=args.device, dtype=args.dtype),
                        EngineOptions().for_max_batch(args.max_batch))
    spec = InputSpec.for_checkpoint(engine.image_keys, engine.state_dim, default_key_map(engine.image_keys),
                                    engine.action_dim, engine.config.chunk_size)
    worker = PolicyWorker(engine, spec, CofactParams(), args.max_batch)
    seconds = worker.warmup(every_bucket=True)
    shapes = engine.euler.shapes
    rows = sorted({r for r, _ in shapes})
    prefixes = sorted({p for _, p in shapes})
    print(f"checkpoint {engine.loaded.path} on {args.device}, --max-batch {args.max_batch}: row buckets "
          f"{engine.options.formable_buckets(args.max_batch)}, prompt buckets of its budget "
          f"{prompt_buckets(engine.config.tokenizer_max_length)}")
    print(f"warm-up: {len(shapes)} shapes ({len(rows)} row buckets x {len(prefixes)} prefix lengths {prefixes}) "
          f"in {seconds:.1f} s ({seconds / len(shapes):.2f} s a shape)")
    t = time.perf_counter()
    served = 0
    for b in (1, 2, 3, 5, 8, args.max_batch):
        for i, task in enumerate(TASKS):
            obs = [{**o, "task": task} for o in observations(engine, b, seed=i)]
            for mode in MODES.values():
                engine.predict(obs, seeded(mode, b))
                served += 1
    after = dict(engine.euler.after_ready)
    print(f"then {served} batches (B = 1, 2, 3, 5, 8, {args.max_batch} x {len(TASKS)} prompt lengths x 3 modes) in "
          f"{time.perf_counter() - t:.1f} s: shapes first met after the warm-up {after.get('shape', 0)}")
    return {"shapes": shapes, "warmup_s": seconds, "after_ready": after}


if __name__ == "__main__":
    main()
