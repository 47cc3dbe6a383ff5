"""The tasks and their subtask sequences (DESIGN section 5; the paper's Tables 3 and 4).

| task | subtasks | object the robot handles |
|---|---|---|
| OHTH_screwdriver | PUO -> HO -> CO-R | screwdriver (robot hands it over) |
| OHTH_screw | PUO -> HO -> CO-R | screw_box (robot hands it over) |
| OHTR_screwdriver | FO -> PD -> CO-R | screwdriver (robot takes it back, puts it down) |
| OCWC | PUO -> OC -> CO-R | cloth (robot holds its edge's handle) |

PUO pick up object, HO hand over, FO fetch object, PD put down, OC object covering,
CO-R cooperation-release.
"""

from __future__ import annotations

__all__ = ["LAID_ON_OBSTACLE", "OBJECTS", "TASKS", "TASK_OBJECT", "fetched_object", "subtasks_of"]

TASKS: dict[str, tuple[str, ...]] = {
    "OHTH_screwdriver": ("PUO", "HO", "CO-R"),
    "OHTH_screw": ("PUO", "HO", "CO-R"),
    "OHTR_screwdriver": ("FO", "PD", "CO-R"),
    "OCWC": ("PUO", "OC", "CO-R"),
}

TASK_OBJECT: dict[str, str] = {
    "OHTH_screwdriver": "screwdriver",
    "OHTH_screw": "screw_box",
    "OHTR_screwdriver": "screwdriver",
    "OCWC": "cloth",
}

OBJECTS: tuple[str, ...] = ("screwdriver", "screw_box", "cloth")
"""Names of the objects the robot handles (grasp/pose ``object``, sim/truth ``objects``)."""

LAID_ON_OBSTACLE: tuple[str, ...] = ("cloth",)
"""Objects a task lays on the obstacle box (OCWC covers it with the cloth): held, they are
not checked against the box (the cloth touches it by design; the corner the gripper holds
is cloth, which the world draws as a 5.9 cm handle)."""


def subtasks_of(task: str) -> tuple[str, ...]:
    """The subtask sequence of ``task``; KeyError names the known tasks."""
    try:
        return TASKS[task]
    except KeyError:
        raise KeyError(f"unknown task {task!r}; known: {', '.join(TASKS)}") from None


def fetched_object(task: str | None) -> str | None:
    """The tool ``task`` takes from the person's hand (a fetch, FO), None for any other task."""
    return TASK_OBJECT.get(task) if isinstance(task, str) and "FO" in TASKS.get(task, ()) else None
