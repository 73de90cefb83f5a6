"""Built-in tasks, by name."""

from __future__ import annotations

from .base import Placement, Subtask, Task
from .coffee import Coffee
from .pick_place import PickPlace
from .stack_three import StackThree
from .three_piece_assembly import ThreePieceAssembly
from .transport import Transport
from .transport_handover import TransportHandover

TASKS: dict[str, type[Task]] = {
    "stack_three": StackThree,
    "pick_place": PickPlace,
    "transport": Transport,
    "transport_handover": TransportHandover,
    "coffee": Coffee,
    "three_piece_assembly": ThreePieceAssembly,
}
DEFAULT_TASK = "stack_three"


def make_task(name: str, **config) -> Task:
    """A built-in task by name; `config` are its constructor arguments (see each task's `config()`)."""
    try:
        cls = TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; built-in tasks are {sorted(TASKS)}") from None
    return cls(**config)


__all__ = [
    "DEFAULT_TASK",
    "TASKS",
    "Placement",
    "Subtask",
    "Task",
    "is_builtin",
    "make_task",
    "task_from_env_args",
]


def is_builtin(env_args: dict) -> bool:
    """Whether `env_args` (as `TaskEnv.meta` writes them) name a built-in task."""
    kwargs = env_args.get("env_kwargs", {}) if isinstance(env_args, dict) else {}
    return isinstance(kwargs, dict) and kwargs.get("task") in TASKS


def task_from_env_args(env_args: dict) -> Task:
    """The built-in task variant that recorded a dataset, from its `env_args` (as `TaskEnv.meta` writes)."""
    kwargs = env_args.get("env_kwargs", {}) if isinstance(env_args, dict) else {}
    name = kwargs.get("task")
    if name not in TASKS:
        raise ValueError(
            f"env_args do not name a built-in task (env_name {env_args.get('env_name')!r}); "
            f"built-in tasks are {sorted(TASKS)}"
        )
    return make_task(name, **kwargs.get("task_config", {}))
