"""The vision-override split: a LIBERO task's scene (its objects, layout and initial states) with the instruction
and goal of another task whose object is in that scene, so success means the named object in its place. A policy
that reads the scene instead of the words carries out the scene's own task and fails. The scene's bddl is
rewritten (its (:language), (:obj_of_interest) and (:goal) taken from the named task's) into the user's cache;
the instruction sent is the named task's own, in the benchmark's words."""

from __future__ import annotations

import os
import re
from dataclasses import replace
from pathlib import Path

from cofact_sim.libero_conventions import LiberoTask

CONDITION = "override"


def block(text: str, key: str) -> tuple[int, int]:
    """The span of the bddl block `(:key ...)`, matching parentheses; a ValueError when it is absent."""
    start = text.find(f"(:{key}")
    if start < 0:
        raise ValueError(f"no (:{key} ...) block")
    depth = 0
    for i in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        if depth == 0:
            return start, i + 1
    raise ValueError(f"unbalanced (:{key} ...) block")


def declared_objects(text: str) -> set[str]:
    """The names a bddl declares as objects (`name - type` lines of its (:objects ...))."""
    a, b = block(text, "objects")
    return set(re.findall(r"(\w+)\s+-\s+\w+", text[a:b]))


def objects_of_interest(text: str) -> list[str]:
    a, b = block(text, "obj_of_interest")
    return re.findall(r"\w+", text[a:b])[1:]  # the words after the key


def override_bddl(scene: str, named: str) -> str:
    """`scene`'s bddl with `named`'s language, objects of interest and goal; a ValueError naming the objects of
    interest the scene does not have."""
    missing = [o for o in objects_of_interest(named) if o not in declared_objects(scene)]
    if missing:
        raise ValueError(f"the scene has no {', '.join(missing)}")
    out = scene
    for key in ("goal", "obj_of_interest", "language"):  # the last block first: earlier spans stay valid
        a, b = block(out, key)
        na, nb = block(named, key)
        out = out[:a] + named[na:nb] + out[b:]
    return out


def fits(scene: LiberoTask, named: LiberoTask) -> bool:
    """Whether `named`'s objects are all in `scene`'s scene (so the override can be carried out)."""
    return scene.task_id != named.task_id and all(
        o in declared_objects(scene.bddl_file.read_text()) for o in objects_of_interest(named.bddl_file.read_text()))


def pairs(tasks: list[LiberoTask], task_ids: list[int]) -> tuple[tuple[int, int], ...]:
    """(scene, named) for each of `task_ids`: the next of them, in their order and around, whose object is in the
    scene; a one-line ValueError for a task none fits."""
    out = []
    for k, t in enumerate(task_ids):
        others = task_ids[k + 1:] + task_ids[:k]
        named = next((o for o in others if fits(tasks[t], tasks[o])), None)
        if named is None:
            raise ValueError(f"--override: no other task of --tasks has its object in task {t}'s scene "
                             f"({tasks[t].name}); add one whose object is there")
        out.append((t, named))
    return tuple(out)


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cofactvla" / "libero_override"


def override_task(scene: LiberoTask, named: LiberoTask) -> LiberoTask:
    """The split's task: `scene`'s layout and initial states, `named`'s instruction and goal (its bddl written
    once into the cache, atomically: worker processes may write it at once)."""
    text = override_bddl(scene.bddl_file.read_text(), named.bddl_file.read_text())
    path = cache_dir() / f"{scene.suite}_task{scene.task_id}_as_task{named.task_id}.bddl"
    if not path.is_file() or path.read_text() != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return replace(scene, name=f"{scene.name} as {named.name}", instruction=named.instruction, bddl_file=path,
                   pro=None, override_of=named.task_id, scene_goal=goal_predicates(scene.bddl_file))


def goal_predicates(bddl_file: Path) -> tuple[tuple[str, ...], ...]:
    """A bddl's goal as LIBERO's parser reads it: (("in", "alphabet_soup_1", "basket_1_contain_region"),)."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    return tuple(tuple(p) for p in robosuite_parse_problem(str(bddl_file))["goal_state"])


def goal_holds(env, goal: tuple[tuple[str, ...], ...]) -> bool:
    """Whether every predicate of `goal` holds in the scene now (LIBERO's own predicate check)."""
    return all(env.env._eval_predicate(list(p)) for p in goal)  # noqa: SLF001  (what _check_success calls)
