"""The env's own kinematics as a (perfect) world model, for reference."""
from __future__ import annotations

import torch

from ...world_models.base import WorldModelBase
from .dynamics import DIFF_DRIVE_ACTION_NAMES, DIFF_DRIVE_STATE_NAMES, diff_drive_dynamics
from .objective import DIFF_DRIVE_TARGET_NAMES

__all__ = ["DiffDriveKinematics"]


class DiffDriveKinematics(WorldModelBase):
    """The env's own kinematics as a world model: a perfect model, for reference.

    :meth:`predict` steps ``x, y, theta`` with :func:`diff_drive_dynamics` and copies every further
    entry of the observation (the observed target, with ``observe_target=True``); its predictive
    std is zero. A TensorDict module with the keys of
    :class:`~torchrl_cady.world_models.GaussianWorldModel`.

    Keyword Args:
        observe_target: observations of ``DiffDriveEnv(observe_target=True)`` (6 entries) rather
            than the state (3).
        **dynamics: keywords of :func:`diff_drive_dynamics` (``dt``, ``slip``, ``terrain``...),
            to match the env's.

    Example:
        >>> model = DiffDriveKinematics(observe_target=True)
        >>> obs = torch.tensor([[0.0, 0.0, 0.0, 3.0, 0.0, 0.0]])
        >>> next_obs, loc, scale = model.predict(obs, torch.tensor([[1.0, 0.0]]))
        >>> next_obs
        tensor([[0.1000, 0.0000, 0.0000, 3.0000, 0.0000, 0.0000]])
        >>> float(scale.abs().sum()), model.state_dim
        (0.0, 6)
    """

    def __init__(self, *, observe_target: bool = False, **dynamics) -> None:
        super().__init__()
        self.state_dim = len(DIFF_DRIVE_STATE_NAMES) + (len(DIFF_DRIVE_TARGET_NAMES) if observe_target else 0)
        self.action_dim = len(DIFF_DRIVE_ACTION_NAMES)
        self.dynamics = dynamics
        self.obs_key, self.action_key = "observation", "action"
        self.in_keys = [self.obs_key, self.action_key]
        self.out_keys = [("next", "observation"), ("next", "observation_loc"), ("next", "observation_scale")]

    def predict(self, obs, action, mask=None, *, generator=None):
        """``(next_obs, next_obs, 0)``, each ``[..., state_dim]``; ``mask`` and ``generator`` are unused."""
        state = diff_drive_dynamics(obs[..., :3], action, **self.dynamics)
        next_obs = torch.cat([state, obs[..., 3:]], dim=-1)
        return next_obs, next_obs, torch.zeros_like(next_obs)
