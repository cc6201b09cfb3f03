"""The rollout interface planners and model envs drive, and adapters that give it to any model.

A world model here is anything with a tensor-level

- ``predict(obs, action, mask=None) -> (next_obs sample, predictive mean, predictive std)``, one
  step, each ``[..., n]``; and
- ``rollout(obs, actions, *, propagation="sample") -> states``: start states ``obs`` ``[R, n]``
  and time-major action sequences ``actions`` ``[H, R, p]`` (raw action units) give the imagined
  states ``[H + 1, R, n]`` (``states[0]`` is ``obs``). ``propagation="sample"`` steps to the
  model's sampled next state, ``"mean"`` to its predictive mean.

:class:`RolloutMixin` writes ``rollout`` as a loop over ``predict``; a model that can do better
(CADY: its masks drawn for the whole horizon at once, a fused step) overrides it. Whatever a
model needs internally (causal masks, ensemble members, noise) is its own business: planners only
call ``rollout``. :func:`as_world_model` wraps a module that has only ``predict``, or only a
TensorDict interface, so that it has both.

A model may also have ``predict_unchecked``: ``predict`` without the boundary checks of the
NaN/inf policy (said once in :mod:`torchrl_cady.checks`). Rollouts and imagined envs
step through it where it exists, so a diverging imagined state is scored, not refused, and the
hot loop never synchronises with the device for a check.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

__all__ = ["MEMBER_PROPAGATIONS", "STATE_PROPAGATIONS", "RolloutMixin", "TensorDictPredictor", "as_world_model"]

#: What a rollout step moves to (``rollout(..., propagation=)``, a planner's and a model env's
#: ``propagation``): the model's sampled next state or its predictive mean.
STATE_PROPAGATIONS = ("sample", "mean")

#: How an ensemble's members make one prediction (a model's ``member_propagation``; each model
#: lists those it implements in its ``member_propagations``): ``"moment"`` (the members' mixture,
#: moment-matched, for every row), ``"ts1"`` (each row a member drawn at random at every call) or
#: ``"tsinf"`` (row ``i`` always member ``i % members``: a planner's particle keeps its member over
#: the whole rollout when ``particles`` is a multiple of ``members``), as in PETS (Chua et al., 2018).
MEMBER_PROPAGATIONS = ("moment", "ts1", "tsinf")


def check_propagation(propagation: str) -> int:
    """The index of ``predict``'s output that ``propagation`` steps to (0 sample, 1 mean)."""
    if propagation not in STATE_PROPAGATIONS:
        raise ValueError(f"propagation must be one of {STATE_PROPAGATIONS}, got {propagation!r}")
    return STATE_PROPAGATIONS.index(propagation)


def check_rollout_shapes(obs: torch.Tensor, actions: torch.Tensor) -> None:
    if obs.dim() != 2 or actions.dim() != 3 or actions.shape[1] != obs.shape[0]:
        raise ValueError(
            f"rollout takes obs [R, n] and time-major actions [H, R, p], got {list(obs.shape)} and "
            f"{list(actions.shape)}"
        )


class RolloutMixin:
    """``rollout`` as a loop over the class's ``predict`` (see the module docstring)."""

    def rollout(self, obs: torch.Tensor, actions: torch.Tensor, *, propagation: str = "sample") -> torch.Tensor:
        """Imagined states ``[H + 1, R, n]`` from ``obs`` ``[R, n]`` under ``actions`` ``[H, R, p]``.

        Example:
            >>> class Integrator(RolloutMixin):
            ...     def predict(self, obs, action, mask=None):
            ...         return obs + action, obs + action, torch.zeros_like(obs)
            >>> Integrator().rollout(torch.zeros(2, 1), torch.ones(3, 2, 1))[:, 0, 0].tolist()
            [0.0, 1.0, 2.0, 3.0]
        """
        index = check_propagation(propagation)
        check_rollout_shapes(obs, actions)
        predict = getattr(self, "predict_unchecked", self.predict)
        states = obs.new_empty(actions.shape[0] + 1, *obs.shape)
        states[0] = obs
        for t in range(actions.shape[0]):
            states[t + 1] = predict(states[t], actions[t])[index]
        return states


class _PredictRollout(RolloutMixin, nn.Module):
    """A module with only ``predict``, given ``rollout`` (and its dims, when it declares them)."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module
        for name in ("state_dim", "action_dim"):
            if hasattr(module, name):
                setattr(self, name, getattr(module, name))

    def predict(self, obs, action, mask=None):
        return self.module.predict(obs, action) if mask is None else self.module.predict(obs, action, mask)


class TensorDictPredictor(RolloutMixin, nn.Module):
    """The slower adapter that gives any TensorDict world model ``predict`` and ``rollout``.

    Our world models have both methods; any other :class:`~tensordict.nn.TensorDictModuleBase`
    that reads an observation and an action and writes ``("next", "observation")`` is wrapped in
    this class, which builds one TensorDict per step (hence slower: use a model with its own
    ``rollout`` in hot loops).

    Args:
        module: the TensorDict world model.

    Keyword Args:
        obs_key, action_key: keys the module reads. Default ``"observation"``, ``"action"``.
        next_obs_key: key the module writes the next observation to. Default
            ``("next", "observation")``.
        loc_key, scale_key: optional keys of the predictive mean and std; when the module does not
            write them, ``loc`` is the sample and ``scale`` is zero.
        mask_key: where a given ``mask`` is put for the module to read. Default ``"causal_mask"``.

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> step = TensorDictModule(lambda o, a: o + a, in_keys=["observation", "action"],
        ...                         out_keys=[("next", "observation")])
        >>> next_obs, loc, scale = TensorDictPredictor(step).predict(torch.zeros(3, 2), torch.ones(3, 2))
        >>> next_obs[0].tolist(), scale.abs().sum().item()
        ([1.0, 1.0], 0.0)
    """

    def __init__(
        self,
        module: TensorDictModuleBase,
        *,
        obs_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_obs_key: NestedKey = ("next", "observation"),
        loc_key: NestedKey | None = ("next", "observation_loc"),
        scale_key: NestedKey | None = ("next", "observation_scale"),
        mask_key: NestedKey = "causal_mask",
    ) -> None:
        super().__init__()
        if not isinstance(module, TensorDictModuleBase):
            raise TypeError(f"TensorDictPredictor wraps a TensorDictModuleBase, got {type(module).__name__}")
        self.module = module
        self.obs_key, self.action_key, self.next_obs_key = obs_key, action_key, next_obs_key
        self.loc_key, self.scale_key, self.mask_key = loc_key, scale_key, mask_key
        for name in ("state_dim", "action_dim"):
            if hasattr(module, name):
                setattr(self, name, getattr(module, name))

    def predict(
        self, obs: torch.Tensor, action: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        td = TensorDict({self.obs_key: obs, self.action_key: action}, batch_size=obs.shape[:-1], device=obs.device)
        if mask is not None:
            td.set(self.mask_key, mask)
        td = self.module(td)
        sample = td.get(self.next_obs_key, None)
        if sample is None:
            raise KeyError(
                f"{type(self.module).__name__} did not write {self.next_obs_key!r}; "
                f"it wrote {list(td.keys(True, True))}"
            )
        loc = td.get(self.loc_key, None) if self.loc_key is not None else None
        scale = td.get(self.scale_key, None) if self.scale_key is not None else None
        return sample, sample if loc is None else loc, torch.zeros_like(sample) if scale is None else scale


def as_world_model(world_model: nn.Module) -> nn.Module:
    """``world_model`` itself when it has ``predict`` and ``rollout``, else an adapter that adds them.

    Args:
        world_model: a module with ``predict(obs, action, mask=None)`` (and ideally ``rollout``),
            or a TensorDict module reading ``observation`` / ``action`` and writing
            ``("next", "observation")`` (wrapped in a :class:`TensorDictPredictor`).

    Returns:
        a module with ``predict`` and ``rollout``.

    Raises:
        TypeError: neither a ``predict`` method nor a TensorDict module.

    Example:
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> model = CADYWorldModel.from_preset("cartpole", 4, 1)
        >>> as_world_model(model) is model
        True
    """
    if callable(getattr(world_model, "predict", None)):
        return world_model if callable(getattr(world_model, "rollout", None)) else _PredictRollout(world_model)
    if isinstance(world_model, TensorDictModuleBase):
        return TensorDictPredictor(world_model)
    raise TypeError(
        f"the world model must have a predict(obs, action, mask=None) method or be a TensorDictModuleBase "
        f"reading observation/action and writing ('next', 'observation'); got {type(world_model).__name__}"
    )
