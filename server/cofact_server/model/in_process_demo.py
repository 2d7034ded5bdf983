"""`cofact-in-process-demo` (`make demo-model`): in-process inference of a checkpoint (default: the bundled tiny one),
printing one action chunk per intervention mode for the same observation and noise."""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from cofact_client.vocabulary import PRESETS
from cofact_server.model.checkpoints.loading import default_device, load_policy
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.engine.synthetic import synthetic_observation
from cofact_server.model.params import CofactParams

DEMO_MODES = {label: CofactParams(**PRESETS[name]) for label, name in (
    ("none (plain pi0.5)", "none"), ("ccr", "ccr"), ("opg", "opg"), ("opg+ccr (CofactVLA)", "opg+ccr"), ("cfg", "cfg"))}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--ckpt", default=None, help="checkpoint directory (default: the bundled tiny checkpoint)")
    parser.add_argument("--device", default=default_device())
    parser.add_argument("--task", default="put the red cube on the plate")
    parser.add_argument("--seed", type=int, default=7, help="noise and observation seed")
    parser.add_argument("--json", action="store_true", help="print the chunks as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    engine = CofactPI05(load_policy(args.ckpt, device=args.device))
    obs = synthetic_observation(engine, args.task, args.seed)
    print(f"checkpoint: {engine.loaded.path}  device: {engine.device}  task: {args.task!r}  "
          f"CCR layers: {list(engine.ccr.layers)}")
    results = {}
    np.set_printoptions(precision=3, suppress=True, linewidth=120)
    for name, params in DEMO_MODES.items():
        chunk = engine.predict([obs], [CofactParams(params.mode, params.gamma, params.beta, seed=args.seed)])[0]
        results[name] = chunk.tolist()
        if not args.json:
            print(f"\n{name}: mode={params.mode} gamma={params.gamma} beta={params.beta}  "
                  f"chunk {chunk.shape[0]}x{chunk.shape[1]}, first 3 actions:\n{chunk[:3]}")
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
