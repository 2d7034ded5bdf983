"""Fetching checkpoints and tokenizers from the Hugging Face hub, with one-line errors.

huggingface_hub.snapshot_download does the work: it reads the user's HF_HUB_OFFLINE, HF_HOME /
HF_HUB_CACHE and token (HF_TOKEN or `hf auth login`) itself, shows its own download progress bars,
and resolves a cached snapshot (refs/REVISION -> snapshots/COMMIT) without network when offline.
"""

from __future__ import annotations

import re
from pathlib import Path

# A hub repo id ("org/name") with an optional "@revision" (branch, tag or commit).
REPO_ID = re.compile(r"^(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?:@(?P<revision>[\w./-]+))?$")
# What a lerobot policy repository holds for inference (not training state, not READMEs or media).
CHECKPOINT_FILES = ["*.json", "*.safetensors", "tokenizer/*"]
TOKENIZER_FILES = ["tokenizer*", "special_tokens_map.json", "added_tokens.json", "config.json"]


class HubError(RuntimeError):
    """A repository that cannot be had as asked; the message says why and what to do."""


def parse_repo_id(spec: str) -> tuple[str, str | None] | None:
    """("org/name", revision or None) for a hub reference, None for anything else."""
    m = REPO_ID.match(spec)
    return (m["repo"], m["revision"]) if m else None


def snapshot(repo_id: str, revision: str | None = None, allow_patterns: list[str] | None = None,
             what: str = "checkpoint", repo_type: str | None = None) -> Path:
    """The local snapshot directory of `repo_id` at `revision`, downloaded (with progress) unless cached."""
    from huggingface_hub import constants, snapshot_download
    from huggingface_hub.errors import (
        GatedRepoError,
        HFValidationError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    at = f"{repo_id}@{revision}" if revision else repo_id
    try:
        # offline, a revision given as a commit hash must not reach the hub's file listing either
        return Path(snapshot_download(repo_id, revision=revision, allow_patterns=allow_patterns, repo_type=repo_type,
                                      local_files_only=constants.HF_HUB_OFFLINE))
    except GatedRepoError as exc:
        raise HubError(f"{at}: the {what} is in a gated repository; accept its licence at "
                       f"https://huggingface.co/{repo_id} and log in (`hf auth login` or HF_TOKEN)"
                       f"{_tokenizer_hint(what)}") from exc
    except RevisionNotFoundError as exc:
        raise HubError(f"{at}: no revision {revision!r} in this repository") from exc
    except RepositoryNotFoundError as exc:
        raise HubError(f"{at}: no such {what} repository on the hub (or it is private: log in with "
                       f"`hf auth login` or set HF_TOKEN)") from exc
    except LocalEntryNotFoundError as exc:
        offline = "HF_HUB_OFFLINE is set" if constants.HF_HUB_OFFLINE else "the hub cannot be reached"
        raise HubError(f"{at}: not in the hub cache ({constants.HF_HUB_CACHE}) and {offline}; download it "
                       f"where there is network (`hf download {repo_id}`){_tokenizer_hint(what)}") from exc
    except HFValidationError as exc:
        raise HubError(f"{at}: not a valid hub repository id ({exc})") from exc
    except OSError as exc:  # network failures, disk full, permissions
        raise HubError(f"{at}: cannot fetch the {what} ({type(exc).__name__}: {exc})") from exc


def _tokenizer_hint(what: str) -> str:
    return ", or pass --tokenizer DIR" if what == "tokenizer" else ""
