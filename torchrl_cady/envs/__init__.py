"""Tasks as data, and the machinery to plan and evaluate on them.

A :class:`TaskSpec` says what an env is to the library (its variables, batched reward and
termination, true graph); :data:`TASKS`, :func:`get_task` and :func:`register_task` are the
registry that recipes, benchmarks and tests read. :class:`ModelEnv` is a world model as a torchrl
env; the perturbations (:class:`FrozenSensor`, :class:`ObservationNoise`, :class:`ControlGain`)
are torchrl transforms that compose with any env; :class:`SteadyObjective` and
:class:`UprightObjective` are planning objectives built on a task's reward.

Each task lives in its own module (:mod:`.cartpole`, :mod:`.pusher`, :mod:`.diff_drive`,
:mod:`.inverted_pendulum`, :mod:`.reacher`, :mod:`.point_maze`, :mod:`.fetch`) with its env,
batched reward and termination, true graph and constants; this namespace exports its spec.
Importing this package registers ``torchrl_cady/ContinuousCartPole-v0`` (200-step limit) and
``torchrl_cady/DiffDrive-v0`` with gymnasium; importing it again is harmless.

Example:
    >>> from torchrl_cady.envs import get_task
    >>> task = get_task("cartpole")
    >>> task.state_names, task.make_env(seed=0).action_spec.shape
    (('x', 'x_dot', 'theta', 'theta_dot'), torch.Size([1]))
"""
import importlib
import warnings

import gymnasium

from . import cartpole, diff_drive
from .cartpole import CARTPOLE_TASK
from .diff_drive import DIFF_DRIVE_TASK, diff_drive_mission_task
from .fetch import FETCH_REACH_TASK
from .inverted_pendulum import INVERTED_PENDULUM_TASK
from .model_env import ModelEnv
from .perturbations import ControlGain, FrozenSensor, ObservationNoise
from .point_maze import POINT_MAZE_TASK
from .pusher import PUSHER_TASK
from .reacher import REACHER_TASK
from .registry import TASKS, get_task, register_task
from .task import SteadyObjective, TaskSpec, UprightObjective

__all__ = [
    "TaskSpec", "TASKS", "get_task", "register_task", "ModelEnv",
    "ControlGain", "FrozenSensor", "ObservationNoise", "SteadyObjective", "UprightObjective",
    "CARTPOLE_TASK", "DIFF_DRIVE_TASK", "FETCH_REACH_TASK", "INVERTED_PENDULUM_TASK", "POINT_MAZE_TASK",
    "PUSHER_TASK", "REACHER_TASK", "diff_drive_mission_task",
]

#: Per-task names that left this namespace in 0.2, by the module that holds them; the old import
#: path keeps working for a release, with a DeprecationWarning.
_MOVED = {
    "cartpole": ("CARTPOLE_ACTION_NAMES", "CARTPOLE_ENV_ID", "CARTPOLE_MAX_EPISODE_STEPS", "CARTPOLE_STATE_NAMES",
                 "CARTPOLE_WEAK_EDGES", "THETA_THRESHOLD_RADIANS", "X_THRESHOLD", "ContinuousCartPoleEnv",
                 "cartpole_dynamics", "cartpole_reward", "cartpole_termination", "cartpole_true_graph"),
    "diff_drive": ("DIFF_DRIVE_ACTION_NAMES", "DIFF_DRIVE_ENV_ID", "DIFF_DRIVE_STATE_NAMES", "DIFF_DRIVE_TARGET_NAMES",
                   "MISSIONS", "DiffDriveEnv", "DiffDriveKinematics", "Mission", "diff_drive_dynamics",
                   "diff_drive_reward", "diff_drive_target_reward", "diff_drive_target_termination",
                   "diff_drive_true_graph", "make_mission_env", "random_mission", "register_diff_drive"),
    "fetch": ("fetch_reach_reward",),
    "inverted_pendulum": ("inverted_pendulum_reward", "inverted_pendulum_termination",
                          "inverted_pendulum_true_graph"),
    "point_maze": ("away_from_walls", "point_mass_true_graph", "point_maze_reward"),
    "pusher": ("PUSHER_ACTION_NAMES", "PUSHER_DYNAMIC_INDEX", "PUSHER_DYNAMIC_STATE_NAMES", "PUSHER_ENV_ID",
               "PUSHER_GOAL_INDEX", "PUSHER_MAX_EPISODE_STEPS", "PUSHER_STATE_NAMES", "pusher_reward",
               "pusher_termination"),
    "reacher": ("reacher_reward",),
}
_MOVED_TO = {name: module for module, names in _MOVED.items() for name in names}


def __getattr__(name: str):
    if name in _MOVED_TO:
        module = f"{__name__}.{_MOVED_TO[name]}"
        warnings.warn(f"{__name__}.{name} moved to {module}.{name}", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(module), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _register_envs() -> None:
    if cartpole.CARTPOLE_ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=cartpole.CARTPOLE_ENV_ID,
            entry_point="torchrl_cady.envs.cartpole:ContinuousCartPoleEnv",
            max_episode_steps=cartpole.CARTPOLE_MAX_EPISODE_STEPS,
        )
    diff_drive.register_diff_drive()


_register_envs()
