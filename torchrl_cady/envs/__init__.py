"""Environments with their batched torch reward, termination and ground-truth graphs.

Tasks are data: :class:`TaskSpec` says what an env is to the library (its variables, batched
reward and termination, true graph) and :data:`TASKS` / :func:`get_task` is the registry that
recipes, benchmarks and tests read.

Importing this package registers ``torchrl_cady/ContinuousCartPole-v0`` (200-step limit) and
``torchrl_cady/DiffDrive-v0`` (a differential-drive robot on waypoint missions) with gymnasium;
importing it again is harmless. Perturbations (frozen sensor, observation noise, control gains)
are torchrl transforms that compose with any env. Pusher, InvertedPendulum and Reacher are
gymnasium's own MuJoCo envs, PointMaze and FetchReach gymnasium-robotics' (imported only when one
of their envs is made); this package adds their rewards and terminations as batched torch
functions and their variable layouts.
"""
import gymnasium

from torchrl_cady.envs.task import SteadyObjective, TaskSpec, UprightObjective
from torchrl_cady.envs.cartpole import (
    CARTPOLE_ACTION_NAMES,
    CARTPOLE_ENV_ID,
    CARTPOLE_MAX_EPISODE_STEPS,
    CARTPOLE_STATE_NAMES,
    CARTPOLE_TASK,
    CARTPOLE_WEAK_EDGES,
    THETA_THRESHOLD_RADIANS,
    X_THRESHOLD,
    ContinuousCartPoleEnv,
    cartpole_dynamics,
    cartpole_reward,
    cartpole_termination,
    cartpole_true_graph,
)
from torchrl_cady.envs.diff_drive import (
    DIFF_DRIVE_ACTION_NAMES,
    DIFF_DRIVE_ENV_ID,
    DIFF_DRIVE_STATE_NAMES,
    DIFF_DRIVE_TARGET_NAMES,
    DIFF_DRIVE_TASK,
    MISSIONS,
    DiffDriveEnv,
    DiffDriveKinematics,
    DiffDriveObjective,
    Mission,
    PurePursuit,
    diff_drive_dynamics,
    diff_drive_mission_task,
    diff_drive_reward,
    diff_drive_target_reward,
    diff_drive_target_termination,
    diff_drive_true_graph,
    make_mission_env,
    plot_mission,
    random_mission,
    register_diff_drive,
)
from torchrl_cady.envs.fetch import FETCH_REACH_TASK, fetch_reach_reward
from torchrl_cady.envs.inverted_pendulum import (
    INVERTED_PENDULUM_TASK,
    inverted_pendulum_reward,
    inverted_pendulum_termination,
    inverted_pendulum_true_graph,
)
from torchrl_cady.envs.model_env import ModelEnv
from torchrl_cady.envs.point_maze import POINT_MAZE_TASK, away_from_walls, point_mass_true_graph, point_maze_reward
from torchrl_cady.envs.reacher import REACHER_TASK, reacher_reward
from torchrl_cady.envs.perturbations import ControlGain, FrozenSensor, ObservationNoise
from torchrl_cady.envs.pusher import (
    PUSHER_ACTION_NAMES,
    PUSHER_DYNAMIC_INDEX,
    PUSHER_DYNAMIC_STATE_NAMES,
    PUSHER_ENV_ID,
    PUSHER_GOAL_INDEX,
    PUSHER_MAX_EPISODE_STEPS,
    PUSHER_STATE_NAMES,
    PUSHER_TASK,
    pusher_reward,
    pusher_termination,
)
from torchrl_cady.envs.registry import TASKS, get_task, register_task

__all__ = [
    "TaskSpec",
    "SteadyObjective",
    "UprightObjective",
    "TASKS",
    "get_task",
    "register_task",
    "CARTPOLE_TASK",
    "PUSHER_TASK",
    "DIFF_DRIVE_TASK",
    "INVERTED_PENDULUM_TASK",
    "REACHER_TASK",
    "POINT_MAZE_TASK",
    "FETCH_REACH_TASK",
    "inverted_pendulum_reward",
    "inverted_pendulum_termination",
    "inverted_pendulum_true_graph",
    "reacher_reward",
    "point_maze_reward",
    "point_mass_true_graph",
    "away_from_walls",
    "fetch_reach_reward",
    "DIFF_DRIVE_ACTION_NAMES",
    "DIFF_DRIVE_ENV_ID",
    "DIFF_DRIVE_STATE_NAMES",
    "DIFF_DRIVE_TARGET_NAMES",
    "MISSIONS",
    "DiffDriveEnv",
    "DiffDriveKinematics",
    "DiffDriveObjective",
    "Mission",
    "PurePursuit",
    "diff_drive_dynamics",
    "diff_drive_mission_task",
    "diff_drive_reward",
    "diff_drive_target_reward",
    "diff_drive_target_termination",
    "diff_drive_true_graph",
    "make_mission_env",
    "plot_mission",
    "random_mission",
    "ModelEnv",
    "ControlGain",
    "FrozenSensor",
    "ObservationNoise",
    "CARTPOLE_ACTION_NAMES",
    "CARTPOLE_ENV_ID",
    "CARTPOLE_MAX_EPISODE_STEPS",
    "CARTPOLE_STATE_NAMES",
    "CARTPOLE_WEAK_EDGES",
    "THETA_THRESHOLD_RADIANS",
    "X_THRESHOLD",
    "ContinuousCartPoleEnv",
    "cartpole_dynamics",
    "cartpole_reward",
    "cartpole_termination",
    "cartpole_true_graph",
    "PUSHER_ACTION_NAMES",
    "PUSHER_DYNAMIC_INDEX",
    "PUSHER_DYNAMIC_STATE_NAMES",
    "PUSHER_ENV_ID",
    "PUSHER_GOAL_INDEX",
    "PUSHER_MAX_EPISODE_STEPS",
    "PUSHER_STATE_NAMES",
    "pusher_reward",
    "pusher_termination",
]


def _register_envs() -> None:
    if CARTPOLE_ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=CARTPOLE_ENV_ID,
            entry_point="torchrl_cady.envs.cartpole:ContinuousCartPoleEnv",
            max_episode_steps=CARTPOLE_MAX_EPISODE_STEPS,
        )


_register_envs()
register_diff_drive()
