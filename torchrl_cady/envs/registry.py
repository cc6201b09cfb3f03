"""The task registry: a name -> :class:`~torchrl_cady.envs.TaskSpec` table that recipes,
benchmarks and tests read.

Adding a task is one file (its env, reward and spec, e.g. ``envs/cartpole.py``) and one line
below. A task from another package needs no line here: pass its ``TaskSpec`` directly (recipes
take one from the config with Hydra's ``_target_``), or call :func:`register_task`.
"""
from __future__ import annotations

from .cartpole import CARTPOLE_TASK
from .diff_drive import DIFF_DRIVE_TASK
from .fetch import FETCH_REACH_TASK
from .inverted_pendulum import INVERTED_PENDULUM_TASK
from .point_maze import POINT_MAZE_TASK
from .pusher import PUSHER_TASK
from .reacher import REACHER_TASK
from .task import TaskSpec

__all__ = ["TASKS", "get_task", "register_task"]

#: Every registered task by name.
TASKS: dict[str, TaskSpec] = {task.name: task for task in (
    CARTPOLE_TASK, PUSHER_TASK, DIFF_DRIVE_TASK,
    INVERTED_PENDULUM_TASK, REACHER_TASK, POINT_MAZE_TASK, FETCH_REACH_TASK,
)}


def register_task(task: TaskSpec, *, replace: bool = False) -> TaskSpec:
    """Add ``task`` to :data:`TASKS` under its name (``replace=True`` to overwrite one).

    Args:
        task: the spec.

    Keyword Args:
        replace: overwrite a task of the same name.

    Returns:
        ``task``.

    Raises:
        TypeError: ``task`` not a ``TaskSpec``.
        ValueError: the name is registered already and ``replace`` is False.

    Example:
        >>> spec = TaskSpec("my_cartpole", CARTPOLE_TASK.env_id, CARTPOLE_TASK.state_names, CARTPOLE_TASK.action_names)
        >>> register_task(spec) is get_task("my_cartpole")
        True
        >>> _ = TASKS.pop("my_cartpole")
    """
    if not isinstance(task, TaskSpec):
        raise TypeError(f"register_task takes a TaskSpec, got {type(task).__name__}")
    if task.name in TASKS and TASKS[task.name] is not task and not replace:
        raise ValueError(f"a task named {task.name!r} is registered already; pass replace=True to overwrite it")
    TASKS[task.name] = task
    return task


def get_task(task: str | TaskSpec) -> TaskSpec:
    """The spec of a registered task name, or ``task`` itself when it is a spec already.

    Args:
        task: a name in :data:`TASKS`, or a :class:`~torchrl_cady.envs.TaskSpec`.

    Returns:
        the spec.

    Raises:
        KeyError: an unknown name, listing the registered ones.

    Example:
        >>> get_task("cartpole").state_names
        ('x', 'x_dot', 'theta', 'theta_dot')
    """
    if isinstance(task, TaskSpec):
        return task
    if task not in TASKS:
        raise KeyError(f"unknown task {task!r}; registered: {sorted(TASKS)} (or pass a TaskSpec)")
    return TASKS[task]
