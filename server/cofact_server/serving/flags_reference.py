"""docs/serve_flags.md, cofact-serve's flags as a reference, generated from ServeConfig's fields (their help, choices
and defaults): `python -m cofact_server.serving.flags_reference docs/serve_flags.md` rewrites it, and a test checks
the committed file is what this writes."""

from __future__ import annotations

import dataclasses
import sys
import typing
from pathlib import Path
from typing import Any

from cofact_server.serving.config import ServeConfig

HEADER = """# cofact-serve's flags

[Back to the README](../README.md)

Generated from `ServeConfig` (`server/cofact_server/serving/config.py`) by
`python -m cofact_server.serving.flags_reference docs/serve_flags.md`; `cofact-serve --help` prints the same.
"""


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _shown(value: Any, is_switch: bool) -> str:
    if is_switch:
        return "off"
    if value is None:
        return ""
    if isinstance(value, tuple):
        value = ",".join(map(str, value))
    return f"`{value}`"


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _rows(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(flag, default, choices, help) for each flag of `cls` itself (its groups excluded)."""
    hints = typing.get_type_hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal") or "group_prefix" in f.metadata:
            continue
        flag = f.metadata.get("flag") or "--" + prefix + f.name.replace("_", "-")
        switch = hints[f.name] is bool
        default = _shown(_default(f), switch)
        if env := f.metadata.get("env"):
            default = f"`${env}`" + (f", else {default}" if default else "")
        choices = ", ".join(f"`{c}`" for c in f.metadata.get("choices") or ())
        rows.append((f"`{flag}`", default, choices, _cell(f.metadata["help"])))
    return rows


def _sections(cls: type = ServeConfig) -> list[tuple[str, list[tuple[str, str, str, str]]]]:
    """The top-level flags, then one section per group, in ServeConfig's order (as --help lists them)."""
    hints = typing.get_type_hints(cls)
    sections = [("Checkpoint, model and serving", _rows(cls))]
    for f in dataclasses.fields(cls):
        if "group_prefix" in f.metadata:
            group = hints[f.name]
            sections.append((f"{group.__name__} (`ServeConfig.{f.name}`)", _rows(group, f.metadata["group_prefix"])))
    return sections


def markdown() -> str:
    parts = [HEADER]
    for title, rows in _sections():
        parts.append(f"\n## {title}\n\n| flag | default | choices | what |\n|---|---|---|---|\n")
        parts.extend(f"| {' | '.join(row)} |\n" for row in rows)
    return "".join(parts)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit("usage: python -m cofact_server.serving.flags_reference OUT.md")
    Path(argv[0]).write_text(markdown())


if __name__ == "__main__":
    main()
