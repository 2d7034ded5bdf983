"""Finding the tokenizer a checkpoint's prompts are tokenised with.

In order: `--tokenizer DIR`; the checkpoint's own tokenizer/; a cofact_pi05 config's tokenizer_path
(or the offline word-level one of a small model); else the tokenizer the preprocessor names
(lerobot's pi0.5 names the gated google/paligemma-3b-pt-224), from a local directory of that name,
the user's hub cache or the hub.
"""

from __future__ import annotations

import json
from pathlib import Path

from cofact_server.model.lerobot_type import hub
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.processor_cofact_pi05 import (
    PALIGEMMA_TOKENIZER,
    WORD_TOKENIZER_STEP,
    load_tokenizer,
)

TOKENIZER_DIR = "tokenizer"
PREPROCESSOR_FILE = "policy_preprocessor.json"


class TokenizerNotFound(RuntimeError):
    """The tokenizer cannot be had; the message names it and says how to get it."""


TOKENIZER_STEPS = ("tokenizer_processor", WORD_TOKENIZER_STEP)  # lerobot's, the cofact_pi05 type's


def _tokenizer_step(checkpoint: Path) -> dict:
    try:
        steps = json.loads((checkpoint / PREPROCESSOR_FILE).read_text()).get("steps", [])
    except (OSError, json.JSONDecodeError, AttributeError):
        return {}
    return next((s for s in steps if isinstance(s, dict) and s.get("registry_name") in TOKENIZER_STEPS), {})


def configured_tokenizer_name(checkpoint: Path) -> str | None:
    """The tokenizer_name of the preprocessor's tokenizer step, if the checkpoint names one."""
    return _tokenizer_step(checkpoint).get("config", {}).get("tokenizer_name")


def tokenizer_step_name(checkpoint: Path) -> str:
    """The registry name of the checkpoint's tokenizer step (the key its tokenizer is overridden by)."""
    return _tokenizer_step(checkpoint).get("registry_name", TOKENIZER_STEPS[0])


def load_local_tokenizer(directory: str | Path):
    from transformers import AutoTokenizer

    directory = Path(directory)
    if not directory.is_dir():
        raise TokenizerNotFound(f"{directory}: no such tokenizer directory")
    try:
        return AutoTokenizer.from_pretrained(str(directory), local_files_only=True)
    except (OSError, ValueError, KeyError) as exc:
        raise TokenizerNotFound(f"{directory}: cannot be loaded as a tokenizer ({' '.join(str(exc).split())})") from exc


def resolve_tokenizer(checkpoint: Path, config, override: str | Path | None = None):
    """-> (tokenizer, where it came from, in words)."""
    if override:
        return load_local_tokenizer(override), f"--tokenizer {override}"
    if (checkpoint / TOKENIZER_DIR).is_dir():
        return load_local_tokenizer(checkpoint / TOKENIZER_DIR), f"the checkpoint's {TOKENIZER_DIR}/"
    if isinstance(config, CofactPI05Config) and (config.tokenizer_path or config.model_dimensions):
        try:
            return load_tokenizer(config), f"tokenizer_path {config.tokenizer_path}" if config.tokenizer_path \
                else "the offline word-level tokenizer (small model)"
        except (OSError, ValueError) as exc:
            raise TokenizerNotFound(f"{checkpoint}: the configured tokenizer cannot be loaded ({exc})") from exc
    name = configured_tokenizer_name(checkpoint) or PALIGEMMA_TOKENIZER
    if Path(name).is_dir():
        return load_local_tokenizer(name), name
    repo = hub.parse_repo_id(name)
    if repo is None:
        raise TokenizerNotFound(f"{checkpoint}: the preprocessor names tokenizer {name!r}, which is neither a "
                                "directory nor a hub repo id; pass --tokenizer DIR")
    try:
        directory = hub.snapshot(*repo, allow_patterns=hub.TOKENIZER_FILES, what="tokenizer")
    except hub.HubError as exc:
        gated = (f" ({name} is gated: accept its licence at https://huggingface.co/{name} and log in with "
                 "`hf auth login`)") if name == PALIGEMMA_TOKENIZER and "gated" not in str(exc) else ""
        raise TokenizerNotFound(f"the checkpoint has no {TOKENIZER_DIR}/ and needs tokenizer {exc}{gated}") from exc
    return load_local_tokenizer(directory), f"{name} (hub cache: {directory})"
