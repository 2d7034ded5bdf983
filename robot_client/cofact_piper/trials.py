"""The trial protocol's bookkeeping (no arm, no server): the seeded, balanced order of the trials, the
session directory that makes a series resumable, and the operator on standard input.

Order: for each task, every arm (condition x mode) gets `trials` trials in blocks; a block is a seeded
permutation of the arms followed by its reverse (A B | B A for two arms), so a drift over the session
(battery, light, wear) hits every arm alike. Two trials of one condition in the same half-block pair up
across modes (the same set-up, moments apart): the report compares modes on those pairs.

Session directory: `plan.json` (the settings and the plan; a rerun with other settings is refused),
`trials.jsonl` (one record per trial run, appended whole and flushed; a torn last line from a crash is
dropped on resume), `trials/NNN/` (both cameras as video, steps.jsonl). A trial's last record decides:
`done` trials are kept, `aborted` ones (Ctrl-C mid-trial) are run again on resume.
"""

from __future__ import annotations

import json
import os
import threading
from collections import deque
from pathlib import Path
from typing import TextIO

import numpy as np

CONDITIONS = {
    "standard": "the standard set-up",
    "ood": "the out-of-distribution set-up (lighter plates, the blue checkered tablecloth)",
}


LABEL_PROMPT = "success? [y/n] (a note may follow, e.g. `n dropped the cube`)"


class SessionError(ValueError):
    """The session directory cannot be used with these settings."""


def mode_params(mode: str, beta: float | None, gamma: float | None) -> dict:
    """A trial mode as the CofactVLA parameters it sends: an intervention's name (cofact_client.vocabulary: none,
    ccr, opg, opg+ccr, cfg, add, sub), which pins its server mode, gamma and beta; --gamma/--beta set the strengths of
    the parts each mode turns on (a series' flags apply to all its modes: none stays plain pi0.5, opg without CCR)."""
    from cofact_client.vocabulary import UnknownIntervention, intervention_params

    try:
        return intervention_params(mode, gamma, beta)
    except UnknownIntervention as exc:
        raise ValueError(f"--modes: {exc}") from None


def trial_plan(tasks: list[str], conditions: list[str], modes: list[str], trials: int, seed: int) -> list[dict]:
    """Every trial in the order run: index, task, condition, mode, block, pair (the set-up it shares)."""
    rng = np.random.default_rng(seed)
    arms = [(c, m) for c in conditions for m in modes]
    plan: list[dict] = []
    for task in tasks:
        for block in range((trials + 1) // 2):
            perm = [arms[i] for i in rng.permutation(len(arms))]
            halves = [perm, perm[::-1]] if 2 * block + 1 < trials else [perm]  # an odd count: a last half block
            for half, order in enumerate(halves):
                for condition, mode in order:
                    plan.append({"index": len(plan), "task": task, "condition": condition, "mode": mode,
                                 "block": block, "pair": f"{task}/{condition}/{block}{'ab'[half]}"})
    return plan


class Session:
    def __init__(self, out: Path, settings: dict):
        self.out, self.settings = Path(out), settings
        self.plan_file, self.records_file = self.out / "plan.json", self.out / "trials.jsonl"

    def open(self, plan: list[dict]) -> list[dict]:
        """Create the session, or check a resumed one was started with these settings; the records so far."""
        if self.plan_file.exists():
            saved = json.loads(self.plan_file.read_text())
            if saved["settings"] != self.settings:
                diff = ", ".join(f"{k}: {saved['settings'].get(k)!r} there, {v!r} now"
                                 for k, v in self.settings.items() if saved["settings"].get(k) != v)
                raise SessionError(f"{self.out} holds a session with other settings ({diff}); use another --out")
            return self.records()
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.plan_file.with_suffix(".tmp")
        tmp.write_text(json.dumps({"settings": self.settings, "plan": plan}, indent=1))
        os.replace(tmp, self.plan_file)
        return []

    def records(self) -> list[dict]:
        """Every complete record (a torn last line, from a crash mid-write, is cut off the file)."""
        if not self.records_file.exists():
            return []
        raw = self.records_file.read_bytes()
        lines, good = raw.split(b"\n"), []
        kept = 0
        for line in lines:
            if not line.strip():
                kept += len(line) + 1
                continue
            try:
                good.append(json.loads(line))
            except json.JSONDecodeError:
                break
            kept += len(line) + 1
        if kept < len(raw):
            with self.records_file.open("r+b") as f:
                f.truncate(min(kept, len(raw)))
        return good

    def append(self, record: dict) -> None:
        with self.records_file.open("a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def trial_dir(self, index: int) -> Path:
        d = self.out / "trials" / f"{index:03d}"
        d.mkdir(parents=True, exist_ok=True)
        return d


def remaining(plan: list[dict], records: list[dict]) -> list[dict]:
    """The trials still to run: not done (an aborted trial is run again)."""
    last = {r["index"]: r for r in records}
    return [t for t in plan if last.get(t["index"], {}).get("status") != "done"]


class Operator:
    """The operator on a text stream (standard input): one reader thread, lines queued, so prompts and
    the stop-during-a-trial key read the same stream in order."""

    def __init__(self, stream: TextIO, out: TextIO, stop_word: str = "s", estop_word: str | None = None):
        self.out, self.stop_word, self.estop_word = out, stop_word, estop_word
        self._lines: deque[str] = deque()
        self._closed = False
        self._cv = threading.Condition()
        self.on_estop = None
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: TextIO) -> None:
        for line in stream:
            line = line.strip()
            if self.estop_word and line == self.estop_word and self.on_estop:
                self.on_estop()
                continue
            with self._cv:
                self._lines.append(line)
                self._cv.notify_all()
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def line(self, prompt: str) -> str | None:
        """The next line (None once the stream is closed)."""
        self.say(prompt)
        with self._cv:
            self._cv.wait_for(lambda: self._lines or self._closed)
            return self._lines.popleft() if self._lines else None

    def label(self, prompt: str = LABEL_PROMPT) -> tuple[bool, str] | None:
        """(success, note), asked again until the answer starts with y or n; None once the stream is closed."""
        while True:
            answer = self.line(prompt)
            if answer is None:
                return None
            word, _, note = answer.partition(" ")
            if word.lower() in ("y", "yes", "n", "no"):
                return word.lower().startswith("y"), note.strip()
            self.say(f"{answer!r} is not y or n; answer again")

    def stop_pressed(self) -> bool:
        """The operator typed the stop word (consumed); other lines stay queued for the next prompt."""
        with self._cv:
            if self._lines and self._lines[0].lower() == self.stop_word:
                self._lines.popleft()
                return True
            return False
