"""The differential-drive wheeled robot (Jackal-like) on waypoint missions.

One module per concern: :mod:`.dynamics` (the batched kinematics and the true graph),
:mod:`.missions`, :mod:`.objective` (reward and termination), :mod:`.env` (the gymnasium and
torchrl envs), :mod:`.render`, :mod:`.task` (the task specs) and :mod:`.kinematics` (the
dynamics as a perfect world model). The env steps itself with the same functions the planners
score with, so this package is the single source of truth of the task.
"""
from .dynamics import (DIFF_DRIVE_ACTION_NAMES, DIFF_DRIVE_DT, DIFF_DRIVE_STATE_NAMES, OMEGA_MAX, TERRAIN_WAVELENGTH,
                       V_MAX, diff_drive_dynamics, diff_drive_true_graph, terrain_speed_factor, wrap_angle)
from .env import DIFF_DRIVE_ENV_ID, DiffDriveEnv, make_mission_env, register_diff_drive
from .kinematics import DiffDriveKinematics
from .missions import MISSIONS, Mission, random_mission
from .objective import DIFF_DRIVE_TARGET_NAMES, diff_drive_reward, diff_drive_target_reward, diff_drive_target_termination
from .render import mission_figure
from .task import DIFF_DRIVE_TASK, diff_drive_mission_task

__all__ = [
    "DIFF_DRIVE_ACTION_NAMES", "DIFF_DRIVE_DT", "DIFF_DRIVE_ENV_ID", "DIFF_DRIVE_STATE_NAMES", "DIFF_DRIVE_TARGET_NAMES",
    "DIFF_DRIVE_TASK", "MISSIONS", "OMEGA_MAX", "TERRAIN_WAVELENGTH", "V_MAX",
    "DiffDriveEnv", "DiffDriveKinematics", "Mission",
    "diff_drive_dynamics", "diff_drive_mission_task", "diff_drive_reward", "diff_drive_target_reward",
    "diff_drive_target_termination", "diff_drive_true_graph", "make_mission_env", "mission_figure", "random_mission",
    "register_diff_drive", "terrain_speed_factor", "wrap_angle",
]
