"""`cofact-client libero`'s flags: which suite, LIBERO-Pro families, tasks and --perturb approximations a run
evaluates, judged before the server is reached. The run itself is LiberoEnvironment on the evaluation driver."""

from __future__ import annotations

import argparse
from dataclasses import dataclass


@dataclass(frozen=True)
class LiberoOptions:
    """`cofact-client libero`'s own flags, as typed values."""

    suite: str = "goal"
    pro: str | None = None
    tasks: str = "all"
    max_steps: int | None = None
    perturb: tuple[str, ...] = ()
    plus: str | None = None
    plus_sample: int | None = None
    override: bool = False
    video_dir: str | None = None


def add_libero_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="goal", help="spatial, object, goal, 10 or 90; openpi's names (libero_goal, "
                   "...) and LIBERO-Pro's (libero_goal_swap, ...) too")
    p.add_argument("--pro", default=None, metavar="FAMILIES",
                   help="LIBERO-Pro variants of the suite, each its own condition: comma-separated families "
                   "(lan, object, swap, task, with_mug, with_milk, with_yellow_book, ...) or all")
    p.add_argument("--tasks", default="all", help='task ids, e.g. "0,3,5" or "0-4", or "all"; with --plus, the '
                   "LIBERO-Plus tasks that perturb these tasks")
    p.add_argument("--max-steps", type=int, default=None, help="per-episode step limit (default: the suite's)")
    p.add_argument("--perturb", action="append", default=[], metavar="CATEGORY[:SEVERITY]",
                   help="the project's own approximations of the robustness categories (not LIBERO-Plus): "
                   "camera, robot, language, light, background, noise, layout, or all (repeatable)")
    p.add_argument("--plus", default=None, metavar="DIMS",
                   help="LIBERO-Plus (the paper's table 2), each dimension its own condition, one episode per task: "
                   "comma-separated camera, robot, language, light, background, noise, layout, or all")
    p.add_argument("--plus-sample", type=int, default=None, metavar="N",
                   help="a seeded sample of N LIBERO-Plus tasks per dimension (default: all of them)")
    p.add_argument("--override", action="store_true",
                   help="the vision-override split: each task's scene with the instruction and goal of the next "
                   "--tasks task whose object is in it (success: that object placed)")
    p.add_argument("--video-dir", default=None, help="write an MP4 per episode here")


def wire_keys(meta) -> dict:
    """The wire keys from the server's metadata; a ValueError when LIBERO's two cameras cannot feed it."""
    if not 1 <= len(meta.image_keys) <= 2:
        raise ValueError(f"the server wants {len(meta.image_keys)} camera images ({', '.join(meta.image_keys)}); "
                         "LIBERO has two (agent view, wrist)")
    return {"image_keys": tuple(meta.image_keys), "state_key": meta.state_key, "prompt_key": meta.prompt_key}


def parse_tasks(text: str, n_tasks: int) -> list[int]:
    """"all", "0,3,5" or "0-4" -> task ids; a ValueError that names the problem otherwise."""
    if text == "all":
        return list(range(n_tasks))
    ids: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            ids += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise ValueError(f"--tasks {text!r}: expected task ids such as 0,3,5 or 0-4, or all") from None
    bad = [i for i in ids if not 0 <= i < n_tasks]
    if bad:
        raise ValueError(f"--tasks: task ids {bad} do not exist (the suite has {n_tasks} tasks)")
    return ids


def pro_conditions(suite: str, text: str | None) -> list[str]:
    """--pro's families for this suite ("all": every family it can run here); a clear error otherwise."""
    from cofact_sim import libero_conventions as le

    if not text:
        return []
    available = le.pro_families(suite)
    if not available:
        raise ValueError(f"--pro: LIBERO-Pro has no variants of the {suite} suite (it has them for "
                         f"{', '.join(le.PRO_BASES)})")
    if text == "all":
        return available
    families = [f.strip() for f in text.split(",") if f.strip()]
    for family in families:
        if family not in available:
            problem = le.pro_problem(suite, family) if family in le.PRO_FAMILIES else f"unknown family {family!r}"
            raise ValueError(f"--pro {family}: {problem}; this suite runs {', '.join(available)} or all")
    return families


@dataclass(frozen=True)
class Plan:
    suite: str  # the base suite
    families: list  # LIBERO-Pro families, each a condition
    specs: list  # --perturb's PerturbationSpecs, each a condition
    tasks: dict  # family (None: the original suite) -> its LiberoTasks
    task_ids: list
    plus: dict  # LIBERO-Plus dimension -> its tasks' names (the sample)
    override: tuple = ()  # --override's (scene task, named task) pairs, one condition


def plus_conditions(options: LiberoOptions, suite: str, seed: int) -> dict[str, list[str]]:
    """--plus's dimensions and their tasks (--plus-sample's seeded sample); a one-line ValueError for a suite
    LIBERO-Plus lacks, a sample larger than a dimension, or dimensions whose assets are not installed."""
    from cofact_sim import libero_plus as lp

    if options.plus is None:
        if options.plus_sample is not None:
            raise ValueError("--plus-sample needs --plus")
        return {}
    dims = lp.parse_dimensions(options.plus)
    if problem := lp.installation_problem():
        raise ValueError(f"--plus: {problem}")
    if suite not in lp.SUITES:
        raise ValueError(f"--plus: LIBERO-Plus has no {suite} suite (it has {', '.join(lp.SUITES)})")
    if options.pro or options.perturb:
        raise ValueError("--plus runs alone: LIBERO-Plus's package cannot share a process with LIBERO's; run --pro "
                         "and --perturb with another --out")
    if options.plus_sample is not None and options.plus_sample < 1:
        raise ValueError(f"--plus-sample {options.plus_sample} must be >= 1")
    names = lp.task_names(suite)
    if options.tasks != "all":  # only the perturbations of these LIBERO tasks (a policy trained on a few)
        names = lp.of_base_tasks(names, suite, parse_tasks(options.tasks, len(lp.base_task_names(suite))))
    if missing := lp.missing_assets(dims, names):
        what = "; ".join(f"{d} needs {files}" for d, files in missing.items())
        raise ValueError(f"--plus: LIBERO-plus's own assets are not installed ({what}); fetch them with "
                         f"`{lp.FETCH_COMMAND}`, or leave out {', '.join(missing)}")
    return {d: lp.sample(names, d, options.plus_sample, seed) for d in dims}


def plan_conditions(options: LiberoOptions, seed: int) -> Plan:
    """What the command line asks to run (`seed`: LIBERO-Plus's sample); a ValueError that names the problem
    otherwise."""
    from cofact_sim import libero_conventions as le
    from cofact_sim.perturbations import PerturbationSpec

    suite, suite_family = le.resolve_suite(options.suite)
    plus = plus_conditions(options, suite, seed)
    if plus:  # LIBERO itself is not loaded: its tasks are not run
        return Plan(suite, [], [], {}, [], plus)
    families = pro_conditions(suite, options.pro)
    if suite_family and suite_family not in families:
        families.insert(0, suite_family)
    specs = [s for text in options.perturb for s in PerturbationSpec.parse(text)]
    tasks = {None: le.load_suite(suite)} | {f: le.load_suite(suite, f) for f in families}
    task_ids = parse_tasks(options.tasks, min(len(t) for t in tasks.values()))
    override = ()
    if options.override:
        from cofact_sim import libero_override as lo

        if families or specs:
            raise ValueError("--override runs alone: run --pro and --perturb with another --out")
        override = lo.pairs(tasks[None], task_ids)
        tasks[lo.CONDITION] = [lo.override_task(tasks[None][t], tasks[None][n]) for t, n in override]
    return Plan(suite, families, specs, tasks, task_ids, {}, override)
