"""The mission's reward and termination as batched torch functions of observations.

The reward of a step is the negative Euclidean distance from the next position to the waypoint
active during the step (:func:`diff_drive_reward`). With ``observe_target=True`` the observation
``[x, y, theta, target_x, target_y, target_final]`` carries the active waypoint
(:data:`DIFF_DRIVE_TARGET_NAMES`), so a planner scores imagined states with pure functions of the
observation (:func:`diff_drive_target_reward`, :func:`diff_drive_target_termination`), equal to
the env's own reward and termination step by step.
"""
from __future__ import annotations

import torch

from .dynamics import DIFF_DRIVE_STATE_NAMES

__all__ = ["DIFF_DRIVE_TARGET_NAMES", "diff_drive_reward", "diff_drive_target_reward", "diff_drive_target_termination"]

#: The entries ``observe_target=True`` appends to the state: the active waypoint and whether it is
#: the last one (1.0) or not (0.0).
DIFF_DRIVE_TARGET_NAMES = ("target_x", "target_y", "target_final")
_TARGET, _FINAL = slice(3, 5), 5


def diff_drive_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, target
) -> torch.Tensor:
    """Negative Euclidean distance from the next position to ``target``.

    Args:
        obs: state before the step ``[..., 3]`` (unused; kept for the common signature).
        action: action ``[..., 2]`` (unused).
        next_obs: state after the step ``[..., 3]``.
        target: the active waypoint ``[2]`` (or ``[..., 2]`` broadcasting with ``next_obs``).

    Returns:
        a float tensor ``[...]``.

    Example:
        >>> diff_drive_reward(None, None, torch.tensor([[0.0, 0.0, 0.0], [3.0, 4.0, 1.0]]), (0.0, 0.0))
        tensor([-0., -5.])
    """
    target = torch.as_tensor(target, dtype=next_obs.dtype, device=next_obs.device)
    return -torch.linalg.vector_norm(next_obs[..., :2] - target, dim=-1)


def _check_target_observation(obs: torch.Tensor, name: str) -> None:
    if obs.shape[-1] != len(DIFF_DRIVE_STATE_NAMES) + len(DIFF_DRIVE_TARGET_NAMES):
        raise ValueError(
            f"{name} must end in dimension 6, [x, y, theta, target_x, target_y, target_final], got shape "
            f"{list(obs.shape)}: make the env with observe_target=True"
        )


def diff_drive_target_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The env's reward from observations that carry the target: ``-||next_xy - target||`` with the
    target that ``obs`` observes (the waypoint active during the step).

    Args:
        obs: observation before the step ``[..., 6]`` of ``DiffDriveEnv(observe_target=True)``.
        action: action ``[..., 2]`` (unused; kept for the common signature).
        next_obs: observation after the step ``[..., 6]``; only its position is read.

    Returns:
        a float tensor ``[...]``.

    Example:
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 3.0, 4.0, 0.0]])
        >>> diff_drive_target_reward(obs, None, obs)
        tensor([-5.])
    """
    _check_target_observation(obs, "obs")
    return diff_drive_reward(obs, action, next_obs, obs[..., _TARGET])


def diff_drive_target_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, *, reach_radius: float
) -> torch.Tensor:
    """The env's termination from observations that carry the target: true where ``obs`` observes
    the final waypoint and ``next_obs`` is within ``reach_radius`` of it, and where ``next_obs`` is
    not finite (a diverged imagined state).

    ``reach_radius`` is the mission's: bind it with ``functools.partial`` (as
    :func:`diff_drive_mission_task` does) to get a ``termination_fn(obs, action, next_obs)``. A step
    that reaches the last two waypoints at once (waypoints closer together than the reach radius)
    terminates the env but not this function, which sees only the active one.

    Args:
        obs: observation before the step ``[..., 6]`` of ``DiffDriveEnv(observe_target=True)``.
        action: action ``[..., 2]`` (unused; kept for the common signature).
        next_obs: observation after the step ``[..., 6]``.

    Keyword Args:
        reach_radius: the mission's reach radius in metres.

    Returns:
        a bool tensor ``[...]``.

    Example:
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
        >>> next_obs = obs.clone()
        >>> next_obs[:, 0] = 0.8  # 0.2 m from the target
        >>> diff_drive_target_termination(obs, None, next_obs, reach_radius=0.3)  # only the final one ends
        tensor([ True, False])
    """
    _check_target_observation(obs, "obs")
    finite = torch.isfinite(next_obs).all(dim=-1)
    reached = torch.linalg.vector_norm(next_obs[..., :2] - obs[..., _TARGET], dim=-1) <= reach_radius
    return (reached & (obs[..., _FINAL] > 0.5)) | ~finite
