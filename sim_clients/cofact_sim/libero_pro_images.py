"""The first observation's agent view (as the policy receives it) of one task in the original suite and
in each of its LIBERO-Pro variants, as PNG files, with the instruction each sends:
`python -m cofact_sim.libero_pro_images --suite goal --task 0 --out docs/libero_pro`."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def first_agent_view(task, seed: int):
    """Reset to the task's first initial state, let objects settle (openpi's wait steps), return the
    rotated, padded 224x224 agent view."""
    from cofact_sim import libero_conventions as le

    env = le.make_env(task, seed)
    try:
        env.reset()
        obs = env.set_init_state(task.init_states[0])
        for _ in range(le.NUM_WAIT_STEPS):
            obs, _, _, _ = env.step(le.WAIT_ACTION)
        return le.camera_images(obs)[0]
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    from cofact_client.cli_args import DefaultsHelpFormatter

    p = argparse.ArgumentParser(description=__doc__, formatter_class=DefaultsHelpFormatter)
    p.add_argument("--suite", default="goal", help="a LIBERO suite with LIBERO-Pro variants")
    p.add_argument("--task", type=int, default=0, help="task id")
    p.add_argument("--seed", type=int, default=7, help="environment seed")
    p.add_argument("--out", default="docs/libero_pro", help="PNG files and instructions.json go here")
    p.add_argument("--overwrite", action="store_true", help="render images that are already there again")
    args = p.parse_args(argv)
    from PIL import Image

    from cofact_sim import libero_conventions as le

    try:
        suite, _ = le.resolve_suite(args.suite)
    except le.UnknownSuite as exc:
        print(f"libero_pro_images: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = [None, *le.pro_families(suite)]
    instructions = {}
    for i, family in enumerate(variants):
        t0 = time.perf_counter()
        task = le.load_suite(suite, family)[args.task]
        name = f"{le.suite_name(suite, family)}_task{args.task}.png"
        instructions[family or "original"] = {"image": name, "instruction": task.instruction, "task": task.name}
        if (out / name).exists() and not args.overwrite:  # a rerun finishes what an interrupted one left
            print(f"[{i + 1}/{len(variants)}] {name}: already there", flush=True)
            continue
        Image.fromarray(first_agent_view(task, args.seed)).save(out / name, optimize=True)
        print(f"[{i + 1}/{len(variants)}] {name}: {task.instruction!r} ({time.perf_counter() - t0:.0f} s)", flush=True)
    (out / "instructions.json").write_text(json.dumps(instructions, indent=2, ensure_ascii=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
