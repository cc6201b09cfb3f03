"""The wheeled robot as tasks: system identification (:data:`DIFF_DRIVE_TASK`) and one mission."""
from __future__ import annotations

import functools

from ..task import TaskSpec
from .dynamics import DIFF_DRIVE_ACTION_NAMES, DIFF_DRIVE_STATE_NAMES, diff_drive_true_graph
from .env import DIFF_DRIVE_ENV_ID, make_mission_env
from .missions import Mission, resolve_mission
from .objective import DIFF_DRIVE_TARGET_NAMES, diff_drive_target_reward, diff_drive_target_termination

__all__ = ["DIFF_DRIVE_TASK", "diff_drive_mission_task"]

#: The wheeled robot as a task, for system identification (the state is observed; a mission with its
#: objective is :func:`~torchrl_cady.envs.diff_drive.diff_drive_mission_task`): the registry's ``"diff_drive"``.
DIFF_DRIVE_TASK = TaskSpec(
    name="diff_drive", env_id=DIFF_DRIVE_ENV_ID, state_names=DIFF_DRIVE_STATE_NAMES,
    action_names=DIFF_DRIVE_ACTION_NAMES, true_graph=diff_drive_true_graph, preset="diff_drive",
)


def diff_drive_mission_task(mission: str | Mission = "mission1", **env_kwargs) -> TaskSpec:
    """The wheeled robot on one mission, as a task a planner can be scored on.

    The observation carries the active waypoint (``observe_target=True``): the modelled state is
    ``x, y, theta`` and the target entries are passed through (``task.wrap_model(model)`` is a
    :class:`~torchrl_cady.world_models.PartialStateModel`). The objective is
    :func:`diff_drive_target_reward` and :func:`diff_drive_target_termination` at the mission's
    reach radius; ``info`` is in every tensordict (:func:`make_mission_env`).

    Args:
        mission: a name in :data:`MISSIONS` or a :class:`Mission`.
        **env_kwargs: further keywords of :class:`DiffDriveEnv` (``terrain`` also sets the graph).

    Returns:
        a :class:`~torchrl_cady.envs.TaskSpec` named ``diff_drive_<mission name>``.

    Raises:
        ValueError: an unknown mission name.

    Example:
        >>> task = diff_drive_mission_task("mission2")
        >>> task.modelled_index, task.termination_fn.keywords
        ((0, 1, 2), {'reach_radius': 0.2})
        >>> task.make_env(seed=0).observation_spec["observation"].shape
        torch.Size([6])
    """
    mission = resolve_mission(mission)
    return TaskSpec(
        name=f"diff_drive_{mission.name}", env_id=None, make_base_env=make_mission_env,
        env_kwargs=dict(mission=mission, **env_kwargs, observe_target=True),
        state_names=DIFF_DRIVE_STATE_NAMES, action_names=DIFF_DRIVE_ACTION_NAMES,
        observation_names=DIFF_DRIVE_STATE_NAMES + DIFF_DRIVE_TARGET_NAMES,
        reward_fn=diff_drive_target_reward,
        termination_fn=functools.partial(diff_drive_target_termination, reach_radius=mission.reach_radius),
        true_graph=functools.partial(diff_drive_true_graph, terrain=bool(env_kwargs.get("terrain"))),
        success_key="success", preset="diff_drive",
    )
