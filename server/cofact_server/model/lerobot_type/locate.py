"""Where a checkpoint is: a directory, a bundled name, or a hub repo id (found in, or downloaded into, the user's hub
cache), and the error a checkpoint that cannot be loaded as it is raises (`CheckpointError`). No model code here, so
lerobot's policy type can check a checkpoint is there before it builds a model; the loader above imports it."""

from __future__ import annotations

from pathlib import Path

from cofact_server.model.lerobot_type import hub


class CheckpointError(RuntimeError):
    """A checkpoint directory cannot be loaded as it is; the message says what is wrong."""


# the bundled checkpoints are data in the checkpoints package
BUNDLED_TINY = Path(__file__).parents[1] / "checkpoints" / "tiny"
# Checkpoints shipped in the package, by name: "tiny" (random weights, every code path at CPU speed),
# "libero-object" (a small pi0.5 trained here on LIBERO-object's tasks 0-1), "reach" (CofactVLA fine-tuned on the
# confounded reaching world), "reach-plain" (plain pi0.5 fine-tuned the same way from the same save) and
# "reach-control" (plain pi0.5 trained without the confounder: the benchmark's calibration).
BUNDLED = {"tiny": BUNDLED_TINY, "libero-object": BUNDLED_TINY.parent / "libero-object",
           "reach": BUNDLED_TINY.parent / "reach",
           "reach-plain": BUNDLED_TINY.parent / "reach-plain", "reach-control": BUNDLED_TINY.parent / "reach-control"}

# lerobot's published pi0.5 checkpoints (lerobot 0.6.1's docs and the hub), and the ids it renamed.
PUBLISHED = ("lerobot/pi05_base", "lerobot/pi05_libero_base", "lerobot/pi05_libero_finetuned")
RENAMED = {"lerobot/pi05_libero": "lerobot/pi05_libero_base"}
PUBLISHED_NOTE = ("lerobot publishes pi0.5 as lerobot/pi05_base (to fine-tune from; no normalisation statistics), "
                  "lerobot/pi05_libero_base and lerobot/pi05_libero_finetuned (the one its LIBERO results use)")


def resolve_checkpoint(path: str | Path | None) -> Path:
    """The local directory of a checkpoint given as a directory, a bundled name (default: tiny), or a hub
    repo id "org/name[@revision]" (downloaded into, or found in, the user's hub cache)."""
    if path is None:
        return BUNDLED_TINY
    spec = str(path)
    if Path(spec).exists():
        if not Path(spec).is_dir():
            raise CheckpointError(f"{spec}: not a directory (a checkpoint is a directory with config.json)")
        return Path(spec)
    if spec in BUNDLED:
        return BUNDLED[spec]
    repo = hub.parse_repo_id(spec)
    if repo is None:
        raise CheckpointError(f"{spec}: no such directory, not a bundled checkpoint ({', '.join(BUNDLED)}) "
                              "and not a hub repo id (org/name[@revision])")
    if repo[0] in RENAMED:
        raise CheckpointError(f"{repo[0]} was renamed {RENAMED[repo[0]]} (lerobot v0.6.1); {PUBLISHED_NOTE}")
    try:
        return hub.snapshot(*repo, allow_patterns=hub.CHECKPOINT_FILES, what="checkpoint")
    except hub.HubError as exc:
        note = f"; {PUBLISHED_NOTE}" if repo[0].startswith("lerobot/pi05") and repo[0] not in PUBLISHED else ""
        raise CheckpointError(f"{exc}{note}") from exc
