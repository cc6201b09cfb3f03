"""Pusher: gymnasium's ``Pusher-v5`` (MuJoCo) with its reward as a batched torch function.

The env itself is gymnasium's; this module names its variables and gives planners its reward.
An observation has 23 entries: the 7 joint angles ``qpos[:7]``, the 7 joint velocities
``qvel[:7]``, then the centres of mass of the bodies ``tips_arm`` (the fingertip), ``object``
and ``goal``, xyz each. The goal never moves within an episode (it is fixed at
``[0.45, -0.05, -0.323]``), so a world model only needs the 20 dynamic entries
(:data:`PUSHER_DYNAMIC_INDEX`, the paper's 20-dim Pusher state) and can copy the goal through
(:class:`~torchrl_cady.world_models.PartialStateModel`). Actions are 7 joint torques in
``[-2, 2]``; a step lasts 0.05 s and an episode 100 steps; the env never terminates.

:func:`pusher_reward` reproduces the env's reward from ``next_obs``: ``Pusher-v5`` scores the
state *after* the physics step, using the same body centres of mass that the observation reports.
Observations arrive as float64; torchrl's ``DoubleToFloat`` makes them float32.
"""
from __future__ import annotations

import gymnasium
import torch

from .task import TaskSpec

__all__ = [
    "PUSHER_ACTION_NAMES",
    "PUSHER_DYNAMIC_INDEX",
    "PUSHER_DYNAMIC_STATE_NAMES",
    "PUSHER_ENV_ID",
    "PUSHER_GOAL_INDEX",
    "PUSHER_MAX_EPISODE_STEPS",
    "PUSHER_STATE_NAMES",
    "pusher_reward",
    "pusher_termination",
    "PUSHER_TASK",
]

PUSHER_ENV_ID = "Pusher-v5"
#: The time limit gymnasium registers for the env (100 steps).
PUSHER_MAX_EPISODE_STEPS: int = gymnasium.spec(PUSHER_ENV_ID).max_episode_steps

_XYZ = ("x", "y", "z")
PUSHER_STATE_NAMES: tuple[str, ...] = (
    *(f"q{i}" for i in range(7)),
    *(f"qd{i}" for i in range(7)),
    *(f"tip_{c}" for c in _XYZ),
    *(f"obj_{c}" for c in _XYZ),
    *(f"goal_{c}" for c in _XYZ),
)
#: Joint torques, in the order of the actuators: shoulder pan, shoulder lift, upper-arm roll,
#: elbow flex, forearm roll, wrist flex, wrist roll.
PUSHER_ACTION_NAMES: tuple[str, ...] = tuple(f"tau{i}" for i in range(7))

#: Observation entries that change within an episode: joints, fingertip and object (0..19).
PUSHER_DYNAMIC_INDEX: tuple[int, ...] = tuple(range(20))
#: Observation entries of the goal (20..22), constant within an episode.
PUSHER_GOAL_INDEX: tuple[int, ...] = (20, 21, 22)
PUSHER_DYNAMIC_STATE_NAMES: tuple[str, ...] = tuple(PUSHER_STATE_NAMES[i] for i in PUSHER_DYNAMIC_INDEX)

_TIP, _OBJECT, _GOAL = slice(14, 17), slice(17, 20), slice(20, 23)


def pusher_reward(
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor,
    *,
    near_weight: float = 0.5,
    dist_weight: float = 1.0,
    control_weight: float = 0.1,
) -> torch.Tensor:
    """``Pusher-v5``'s reward of a transition, batched over any leading dimensions.

    ``-near_weight ||obj - tip|| - dist_weight ||obj - goal|| - control_weight ||a||^2`` with the
    fingertip, object and goal positions read from ``next_obs`` (the env scores the state after
    the step) and the control cost on the action as given, unclipped, as the env computes it. The
    default weights are the env's (its ``reward_near_weight``, ``reward_dist_weight`` and
    ``reward_control_weight``).

    Args:
        obs: observation before the step ``[..., 23]`` (unused; kept for the common signature).
        action: torques ``[..., 7]``.
        next_obs: observation after the step ``[..., 23]``.

    Keyword Args:
        near_weight, dist_weight, control_weight: the weights of the three terms.

    Returns:
        the reward ``[...]``, in the dtype of ``next_obs``.

    Example:
        >>> next_obs = torch.zeros(2, 23)
        >>> next_obs[:, 17] = 1.0  # object 1 m from the fingertip and from the goal
        >>> pusher_reward(None, torch.ones(2, 7), next_obs)
        tensor([-2.2000, -2.2000])
    """
    if next_obs.shape[-1] != len(PUSHER_STATE_NAMES):
        raise ValueError(f"next_obs must end in dimension {len(PUSHER_STATE_NAMES)}, got shape {list(next_obs.shape)}")
    if action.shape[-1] != len(PUSHER_ACTION_NAMES):
        raise ValueError(f"action must end in dimension {len(PUSHER_ACTION_NAMES)}, got shape {list(action.shape)}")
    obj = next_obs[..., _OBJECT]
    near = torch.linalg.vector_norm(obj - next_obs[..., _TIP], dim=-1)
    dist = torch.linalg.vector_norm(obj - next_obs[..., _GOAL], dim=-1)
    control = action.to(next_obs.dtype).pow(2).sum(-1)
    return -near_weight * near - dist_weight * dist - control_weight * control


def pusher_termination(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``Pusher-v5`` never terminates; only a non-finite (diverged, imagined) ``next_obs`` does.

    Args:
        obs: observation before the step (unused; kept for the common signature).
        action: action (unused; kept for the common signature).
        next_obs: observation after the step ``[..., 23]``.

    Returns:
        a bool tensor ``[...]``.

    Example:
        >>> next_obs = torch.zeros(2, 23)
        >>> next_obs[1, 3] = float("nan")
        >>> pusher_termination(None, None, next_obs)
        tensor([False,  True])
    """
    return ~torch.isfinite(next_obs).all(dim=-1)


#: Pusher-v5 as a task: the 20 dynamic entries are modelled, the goal is passed through.
PUSHER_TASK = TaskSpec(
    name="pusher", env_id=PUSHER_ENV_ID, state_names=PUSHER_DYNAMIC_STATE_NAMES, action_names=PUSHER_ACTION_NAMES,
    reward_fn=pusher_reward, termination_fn=None, float64=True, observation_names=PUSHER_STATE_NAMES, preset="pusher",
)
