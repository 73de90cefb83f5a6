"""Built-in tasks, by name."""

from __future__ import annotations

from .base import Placement, Subtask, Task
from .stack_three import StackThree

TASKS: dict[str, type[Task]] = {"stack_three": StackThree}
DEFAULT_TASK = "stack_three"


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise KeyError(f"unknown task {name!r}; built-in tasks are {sorted(TASKS)}") from None


__all__ = ["DEFAULT_TASK", "TASKS", "Placement", "Subtask", "Task", "make_task"]
