"""A world model of part of the state: the other entries are copied through unchanged."""
from __future__ import annotations

from typing import Sequence

import torch

from .base import GaussianWorldModel, WorldModelBase
from .common import as_dtype, check_finite
from .rollout import check_rollout_shapes

__all__ = ["PartialStateModel"]


class PartialStateModel(WorldModelBase):
    """Wraps a world model of the state entries ``modelled_index``; every other entry stays as it is.

    Some observations carry entries that never change within an episode (Pusher's goal). Learning
    their constant dynamics wastes capacity and adds noise, so the wrapped model (a
    :class:`~torchrl_cady.world_models.CADYWorldModel` or
    :class:`~torchrl_cady.world_models.PETSWorldModel`) models only the ``m`` entries
    ``obs[..., modelled_index]``, and this wrapper presents it on the full ``n``-dim observation:
    planners, :class:`~torchrl_cady.envs.ModelEnv`,
    :func:`~torchrl_cady.world_models.fit_world_model`,
    :class:`~torchrl_cady.world_models.GaussianNLLLoss` and
    :func:`~torchrl_cady.causal.estimate_causal_structure` take it in place of the inner model.

    What is full-size and what is the inner model's:

    - observations (``obs``, ``next_obs``) are always the full ``[..., n]``; ``state_dim`` is
      ``n``. :meth:`predict` returns full ``(sample, loc, scale)``, with the passthrough entries of
      ``sample`` and ``loc`` copied from ``obs`` and their ``scale`` exactly 0;
    - everything causal or normalised is the inner model's: ``mask`` ``[..., m + p, m]`` (and the
      TensorDict entry at ``mask_key``), :attr:`structure` (its variable names are the
      modelled entries'), :meth:`inputs` ``[..., m + p]`` (it takes the full ``obs``),
      :meth:`normalized_forward`, :attr:`input_normalizer` and :attr:`output_normalizer`.

    Parameters, buffers, ``state_dict`` (under ``world_model.``), ``train()`` / ``eval()`` and
    :meth:`num_parameters` are the inner model's. The TensorDict keys are the inner model's at
    construction (configure them there), with :class:`GaussianWorldModel`'s behaviour: reads the
    observation, the action and, when present, the causal mask; writes sample, loc and scale.

    Args:
        world_model: the inner :class:`GaussianWorldModel`, of ``m = len(modelled_index)`` states.
        state_dim: ``n``, the size of the full observation.
        modelled_index: the ``m`` distinct entries of the observation the inner model predicts,
            in the order of its state variables.

    Example:
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> inner = CADYWorldModel(["x", "v"], ["u"])
        >>> model = PartialStateModel(inner, 3, [0, 1])  # entry 2 (a goal, say) is copied through
        >>> obs = torch.tensor([[0.1, 0.2, 5.0]])
        >>> sample, loc, scale = model.predict(obs, torch.zeros(1, 1))
        >>> sample.shape, sample[0, 2].item(), scale[0, 2].item()
        (torch.Size([1, 3]), 5.0, 0.0)
        >>> model.passthrough_index.tolist(), model.num_parameters() == inner.num_parameters()
        ([2], True)
    """

    def __init__(
        self, world_model: GaussianWorldModel, state_dim: int, modelled_index: Sequence[int] | torch.Tensor
    ) -> None:
        super().__init__()
        if not isinstance(world_model, GaussianWorldModel):
            raise TypeError(
                f"world_model must be a GaussianWorldModel (CADY or PETS), got {type(world_model).__name__}"
            )
        state_dim = int(state_dim)
        index = torch.as_tensor(modelled_index)
        if index.dim() != 1 or index.numel() == 0 or index.is_floating_point() or index.dtype == torch.bool:
            raise ValueError(f"modelled_index must be a non-empty 1-D sequence of integers, got {modelled_index!r}")
        index = index.long()
        if not bool(((index >= 0) & (index < state_dim)).all()):
            raise ValueError(f"modelled_index {index.tolist()} has entries outside [0, {state_dim})")
        if index.unique().numel() != index.numel():
            raise ValueError(f"modelled_index {index.tolist()} repeats entries")
        if world_model.state_dim != index.numel():
            raise ValueError(
                f"the world model predicts {world_model.state_dim} state entries but modelled_index selects "
                f"{index.numel()}"
            )
        passthrough = torch.ones(state_dim, dtype=torch.bool)
        passthrough[index] = False
        self.world_model = world_model
        self.state_dim = state_dim
        # Construction settings, not learned state: moved by .to(), left out of state_dict.
        self.register_buffer("modelled_index", index, persistent=False)
        self.register_buffer("passthrough_index", passthrough.nonzero().squeeze(-1), persistent=False)
        self.obs_key, self.action_key, self.mask_key = world_model.obs_key, world_model.action_key, world_model.mask_key
        self.in_keys = list(world_model.in_keys)
        self.out_keys = list(world_model.out_keys)

    # --- the inner model's pieces ---------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        return self.world_model.action_dim

    @property
    def structure(self):
        """The inner model's causal structure, over the modelled entries and the actions."""
        return self.world_model.structure

    @property
    def mask_mode(self) -> str:
        """The inner model's mask mode (CADY), settable here."""
        return self.world_model.mask_mode

    @mask_mode.setter
    def mask_mode(self, value: str) -> None:
        self.world_model.mask_mode = value

    @property
    def dtype(self) -> torch.dtype:
        return self.world_model.dtype

    @property
    def input_normalizer(self):
        return self.world_model.input_normalizer

    @property
    def output_normalizer(self):
        return self.world_model.output_normalizer

    def num_parameters(self) -> int:
        """The inner model's trainable parameters (the wrapper adds none)."""
        return self.world_model.num_parameters()

    # --- full observations in -------------------------------------------------------------------
    def modelled_entries(self, obs: torch.Tensor, name: str = "observation") -> torch.Tensor:
        """The modelled entries ``[..., m]`` of a full observation ``[..., n]``."""
        if obs.shape[-1:] != (self.state_dim,):
            raise ValueError(f"{name} must end in dimension {self.state_dim}, got shape {list(obs.shape)}")
        return obs.index_select(-1, self.modelled_index)

    def inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The inner model's normalised input ``[..., m + p]`` from the full ``obs`` ``[..., n]``."""
        return self.world_model.inputs(self.modelled_entries(obs), action)

    def normalized_forward(
        self, x: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The inner model's: mean and log-variance ``[..., m]`` from its normalised inputs ``[..., m + p]``."""
        return self.world_model.normalized_forward(x, mask)

    def fit_normalizers(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Fit the inner model's statistics on the modelled entries of full transitions."""
        next_state = self.modelled_entries(next_obs, "next observation")
        self.world_model.fit_normalizers(self.modelled_entries(obs), action, next_state)

    def loss(self, obs, action, next_obs, mask=None, **kwargs) -> torch.Tensor:
        """The inner model's training loss on the modelled entries; ``kwargs`` go to it (PETS: ``per_member``)."""
        next_state = self.modelled_entries(next_obs, "next observation")
        return self.world_model.loss(self.modelled_entries(obs), action, next_state, mask, **kwargs)

    def predict(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor | None = None, *,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step in raw units, full size: ``(sample, loc, scale)``, each ``[..., n]``.

        The modelled entries are the inner model's prediction (``mask`` ``[..., m + p, m]`` is its
        mask); the others are ``obs``'s in ``sample`` and ``loc`` and 0 in ``scale``. Inputs are cast
        and checked as the inner model's ``predict`` does (every entry of ``obs``, passthrough too).
        """
        obs, action = as_dtype("observation", obs, self.dtype), as_dtype("action", action, self.dtype)
        self.modelled_entries(obs)  # the shape check, before the values are
        check_finite("observation", obs)
        check_finite("action", action)
        return self.predict_unchecked(obs, action, mask, generator=generator)

    def predict_unchecked(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor | None = None, *, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`predict` without its casts and value checks: the step of rollouts and imagined envs."""
        sample, loc, scale = self.world_model.predict_unchecked(self.modelled_entries(obs), action, mask, generator=generator)
        index = self.modelled_index
        full_scale = torch.zeros_like(obs).index_copy(-1, index, scale)
        return obs.index_copy(-1, index, sample), obs.index_copy(-1, index, loc), full_scale

    def rollout(self, obs: torch.Tensor, actions: torch.Tensor, *, propagation: str = "sample") -> torch.Tensor:
        """The inner model's rollout of the modelled entries; the others stay at ``obs``'s values."""
        check_rollout_shapes(obs, actions)
        inner = self.world_model.rollout(self.modelled_entries(obs), actions, propagation=propagation)
        states = obs.unsqueeze(0).expand(inner.shape[0], *obs.shape).clone()
        return states.index_copy_(-1, self.modelled_index, inner)

    def attributed_mean(self, x: torch.Tensor) -> torch.Tensor:
        """The inner model's attributed function (see ``CADYWorldModel.attributed_mean``)."""
        return self.world_model.attributed_mean(x)

    def extra_repr(self) -> str:
        return f"state_dim={self.state_dim}, modelled_index={self.modelled_index.tolist()}"
