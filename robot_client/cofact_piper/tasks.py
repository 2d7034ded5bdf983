"""The paper's real-robot tasks (section 4.1 and appendix table 6)."""

from __future__ import annotations

TASKS = {
    "I": "remove the cuboid from the blue plate",
    "II": "move the tennis ball from the yellow plate to the blue plate",
    "III": "put the apple on the yellow plate",
    "IV": "pick the red cube into the yellow plate",
    "A-1": "Pick the apple into plate",
    "A-2": "Pick the tennis into bowl",
    "A-3": "Place the eggplant into the bowl",
    "A-4": "Place the tissue into the plate",
    "A-5": "Stack the bag on the plate",
    "A-6": "Open the drawer",
    "A-7": "Close the drawer",
    "A-8": "Open the drawer and pick up the apple",
    "A-9": "Pick the pen and insert into cup",
}

# Where every task starts: joints (rad) and gripper stroke (m); a raised, open pose over the table.
HOME_POSE = ([0.0, 0.45, -0.75, 0.0, 0.35, 0.0], 0.06)


def instruction_for(task: str | None, free_text: str | None) -> str:
    if free_text:
        return free_text
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)} (see --list-tasks)")
    return TASKS[task]


def task_table() -> str:
    return "\n".join(f"{tid:>4}  {text}" for tid, text in TASKS.items())
