"""FetchReach: gymnasium-robotics' ``FetchReachDense-v4``, a 7-DoF arm moving its gripper to a goal.

The env's observation is a dict; the flat observation here is ``observation`` (10: gripper
position ``x, y, z``, the two finger positions, the gripper's linear velocity times the step
time, the two finger velocities) then ``desired_goal`` (3). ``achieved_goal`` is the gripper
position again and is left out. The gripper's position and velocity are modelled; the fingers
(blocked shut in FetchReach: they move by less than 1e-3) and the goal (fixed in an episode) are
passed through. Actions are position increments of the gripper in ``[-1, 1]^4`` (the fourth, the
fingers, has no effect here); an episode lasts 50 steps and never terminates.

The dense reward is ``-||gripper - goal||`` after the step; ``info["is_success"]`` says the
distance is below 0.05. The env needs the joint-accessor fix of
``torchrl_cady.envs._robotics_compat`` under our mujoco, applied when the env is made.
The arm's causal graph is not written down here (its mocap weld couples the axes through the arm).
"""
from __future__ import annotations

from functools import partial

import torch

from .robotics import make_robotics_env
from .task import TaskSpec

__all__ = ["FETCH_REACH_ENV_ID", "FETCH_REACH_OBSERVATION_NAMES", "FETCH_REACH_STATE_NAMES", "FETCH_REACH_TASK",
           "fetch_reach_reward"]

FETCH_REACH_ENV_ID = "FetchReachDense-v4"
_XYZ = ("x", "y", "z")
FETCH_REACH_OBSERVATION_NAMES: tuple[str, ...] = (
    *(f"grip_{c}" for c in _XYZ), "finger_l", "finger_r", *(f"grip_v{c}" for c in _XYZ), "finger_vl", "finger_vr",
    *(f"goal_{c}" for c in _XYZ),
)
FETCH_REACH_STATE_NAMES: tuple[str, ...] = (*(f"grip_{c}" for c in _XYZ), *(f"grip_v{c}" for c in _XYZ))
#: The env's success threshold (``distance_threshold``).
FETCH_SUCCESS_DISTANCE = 0.05


def fetch_reach_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The dense reward ``-||gripper - goal||`` of ``next_obs`` ``[..., 13]``, batched.

    Args:
        obs, action, next_obs: a batch of transitions ``[..., dim]`` (only those the function reads
            need be given).

    Returns:
        the reward ``[...]``.

    Example:
        >>> next_obs = torch.zeros(1, 13)
        >>> next_obs[:, 10:13] = torch.tensor([0.3, 0.0, 0.4])
        >>> fetch_reach_reward(None, None, next_obs)
        tensor([-0.5000])
    """
    return -torch.linalg.vector_norm(next_obs[..., 0:3] - next_obs[..., 10:13], dim=-1)


#: FetchReachDense-v4 as a task: the gripper modelled, fingers and goal passed through; no preset.
FETCH_REACH_TASK = TaskSpec(
    name="fetch_reach", env_id=None, make_base_env=partial(make_robotics_env, FETCH_REACH_ENV_ID),
    state_names=FETCH_REACH_STATE_NAMES, action_names=("dx", "dy", "dz", "fingers"), reward_fn=fetch_reach_reward,
    float64=True, observation_keys=("observation", "desired_goal"), observation_names=FETCH_REACH_OBSERVATION_NAMES,
    success_key="is_success",
)
