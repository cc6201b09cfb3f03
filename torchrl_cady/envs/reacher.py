"""Reacher: gymnasium's ``Reacher-v5`` (MuJoCo) with its reward in torch.

A two-link arm reaches a target in the plane. The observation has 10 entries: ``cos q0, cos q1,
sin q0, sin q1``, the target's ``x, y``, the joint velocities ``qd0, qd1``, and the fingertip
minus the target, ``x, y``. The target is fixed within an episode, so it is passed through
(not modelled); the other 8 entries are. Actions are two joint torques in ``[-1, 1]``; a step
lasts 0.02 s, an episode 50 steps; the env never terminates.

The reward is read after the step: ``-||fingertip - target|| - ||a||^2`` (``Reacher-v5``'s
weights are 1 and 1; its fingertip and target share their height, so the observation's planar
difference gives the distance exactly). Observations arrive as float64.
"""
from __future__ import annotations

import gymnasium
import torch

from .task import TaskSpec

__all__ = ["REACHER_ENV_ID", "REACHER_OBSERVATION_NAMES", "REACHER_STATE_NAMES", "REACHER_TASK", "reacher_reward"]

REACHER_ENV_ID = "Reacher-v5"
REACHER_OBSERVATION_NAMES: tuple[str, ...] = (
    "cos_q0", "cos_q1", "sin_q0", "sin_q1", "target_x", "target_y", "qd0", "qd1", "tip_to_target_x", "tip_to_target_y",
)
#: The modelled entries: everything but the target.
REACHER_STATE_NAMES: tuple[str, ...] = tuple(n for n in REACHER_OBSERVATION_NAMES if not n.startswith("target_"))
REACHER_MAX_EPISODE_STEPS: int = gymnasium.spec(REACHER_ENV_ID).max_episode_steps
_TIP_TO_TARGET = slice(8, 10)


def reacher_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, *, dist_weight: float = 1.0, control_weight: float = 1.0
) -> torch.Tensor:
    """``Reacher-v5``'s reward of a transition, batched: ``-dist_weight ||tip - target|| - control_weight ||a||^2``.

    The distance is read from ``next_obs`` (the env scores the state after the step); the default
    weights are the env's ``reward_dist_weight`` and ``reward_control_weight``.

    Args:
        obs, action, next_obs: a batch of transitions (``obs`` is not read).

    Keyword Args:
        dist_weight, control_weight: the two terms' weights.

    Returns:
        the reward ``[...]``.

    Example:
        >>> next_obs = torch.zeros(1, 10)
        >>> next_obs[:, 8:10] = torch.tensor([0.3, 0.4])
        >>> reacher_reward(None, torch.ones(1, 2), next_obs)
        tensor([-2.5000])
    """
    distance = torch.linalg.vector_norm(next_obs[..., _TIP_TO_TARGET], dim=-1)
    return -dist_weight * distance - control_weight * action.to(next_obs.dtype).pow(2).sum(-1)


#: Reacher-v5 as a task: 8 entries modelled, the target passed through; no preset.
REACHER_TASK = TaskSpec(
    name="reacher", env_id=REACHER_ENV_ID, state_names=REACHER_STATE_NAMES, action_names=("tau0", "tau1"),
    reward_fn=reacher_reward, float64=True, observation_names=REACHER_OBSERVATION_NAMES,
)
