"""A plain pi05 checkpoint as a cofact_pi05 one, for lerobot's own tools (which take the policy type from
config.json and refuse --policy.type beside --policy.path):

    python -m cofact_server.model.checkpoints.as_cofact lerobot/pi05_libero_finetuned out/pi05_libero_cofact
    lerobot-eval --policy.path=out/pi05_libero_cofact --policy.cofact_mode=opg+ccr ...

The new directory's config.json is the source's with type cofact_pi05 (every pi05 field kept; the CofactVLA fields
take their defaults or the flags); the weights and processor files are symbolic links to the source's, so nothing
is copied. cofact-serve needs none of this: it serves a pi05 checkpoint with the counterfactual engine as it is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cofact_server.model.checkpoints.loading import resolve_checkpoint
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.locate import CheckpointError


def as_cofact(source: str, dest: Path, mode: str = "opg+ccr", gamma: float | None = None,
              beta: float | None = None) -> Path:
    """`mode`: an intervention name (cofact_client.vocabulary); gamma/beta: its strengths (None: the name's own)."""
    src = resolve_checkpoint(source)
    config_file = src / "config.json"
    if not config_file.is_file():
        raise CheckpointError(f"{src}: no config.json; is this a lerobot checkpoint directory?")
    config = json.loads(config_file.read_text())
    if config.get("type") != "pi05":
        raise CheckpointError(f"{config_file}: policy type {config.get('type')!r}; only a 'pi05' checkpoint "
                              "is converted")
    CofactPI05Config(cofact_mode=mode, cofact_gamma=gamma, cofact_beta=beta)  # names a bad value before writing
    if dest.exists() and any(dest.iterdir()):
        raise CheckpointError(f"{dest}: exists and is not empty")
    dest.mkdir(parents=True, exist_ok=True)
    for item in src.iterdir():
        if item.name != "config.json":
            (dest / item.name).symlink_to(item.resolve())
    config.update({"type": "cofact_pi05", "cofact_mode": mode, "cofact_gamma": gamma, "cofact_beta": beta})
    (dest / "config.json").write_text(json.dumps(config, indent=4) + "\n")
    return dest


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m cofact_server.model.checkpoints.as_cofact",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a pi05 checkpoint: directory, bundled name or hub id org/name[@revision]")
    p.add_argument("dest", type=Path, help="the cofact_pi05 checkpoint directory to write (new or empty)")
    p.add_argument("--mode", default="opg+ccr", help="the intervention of lerobot's loops: none, ccr, opg, opg+ccr, "
                   "cfg, add, sub")
    p.add_argument("--gamma", type=float, default=None, help="its guidance scale (default: the intervention's)")
    p.add_argument("--beta", type=float, default=None, help="its CCR strength (default: the intervention's)")
    args = p.parse_args(argv)
    try:
        out = as_cofact(args.source, args.dest, args.mode, args.gamma, args.beta)
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"as_cofact: {' '.join(str(exc).split())}", file=sys.stderr)
        raise SystemExit(2) from None
    applied = CofactPI05Config(cofact_mode=args.mode, cofact_gamma=args.gamma, cofact_beta=args.beta).cofact_params()
    print(f"wrote {out} (cofact_pi05, {args.mode}: mode {applied.mode}, gamma {applied.gamma:g}, beta "
          f"{applied.beta:g}; files linked to "
          f"{resolve_checkpoint(args.source)})")


if __name__ == "__main__":
    main()
