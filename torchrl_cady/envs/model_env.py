"""A batch-unlocked torchrl env that steps a world model: imagined rollouts with real-env specs."""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase

from ..world_models.rollout import as_world_model, check_propagation

__all__ = ["ModelEnv"]

TransitionFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class ModelEnv(ModelBasedEnvBase):
    """A torchrl env whose step is one world-model prediction, scored by the real env's functions.

    The specs (observation ``obs_key``, action, reward, done / terminated / truncated) are
    copied from ``env`` without its batch dimensions (a continuous observation keeps its shape
    and dtype but loses its bounds, which a model's prediction may leave; other observation
    keys of ``env`` are dropped), and the env is batch-unlocked: it steps a
    TensorDict of any batch size in one model call, which is what torchrl's planners
    (``torchrl.modules.CEMPlanner``) and imagined rollouts need. A step reads ``observation``
    and ``action`` (and ``causal_mask`` when present, e.g. written by a
    :class:`~torchrl_cady.causal.CausalMaskSampler` in a ``TransformedEnv``; otherwise the model
    draws its own mask), predicts the next observation with the model's ``predict`` (any
    TensorDict world model works through :class:`~torchrl_cady.world_models.TensorDictPredictor`),
    and writes ``reward = reward_fn(obs, action, next_obs)`` and ``terminated = done =
    termination_fn(...)`` (never truncated; add a ``StepCounter`` for a time limit). Gradients
    flow through a step unless the caller disables them.

    Reset draws initial observations, in this order:

    - ``env.reset(td, set_state=True)`` with ``observation`` in ``td``: copied from ``td``
      (start imagined rollouts from real states);
    - ``initial_observations`` a callable: ``initial_observations(batch_shape) -> [*batch, n]``;
    - ``initial_observations`` a tensor ``[K, n]``: rows drawn uniformly with replacement;
    - ``None`` (default): a pool of ``num_reset_samples`` observations collected, the first time
      one is needed, by resetting ``env`` (so it follows the real reset distribution; note that
      this resets ``env``).

    Args:
        world_model: a model with ``predict(obs, action, mask=None)`` or a TensorDict world model.
        env: the real env the specs are copied from (and, by default, initial states drawn from).
        reward_fn: batched ``reward_fn(obs, action, next_obs) -> [...]``, the env's own.
        termination_fn: optional batched ``termination_fn(obs, action, next_obs) -> bool [...]``.

    Keyword Args:
        initial_observations: see above.
        num_reset_samples: size of the pool drawn from ``env``. Default 256.
        obs_key: the observation key. Default ``"observation"``.
        mask_key: key of an explicit causal mask; default the model's ``mask_key`` (CADY:
            ``"causal_mask"``), ``None`` to never pass one.
        propagation: ``"sample"`` (default) steps to the model's sampled next state, ``"mean"`` to
            its predictive mean.
        device: default the model's device.

    Example:
        >>> import torchrl_cady.envs
        >>> from torchrl.envs import GymEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_cady.envs.cartpole import CARTPOLE_ENV_ID, cartpole_reward, cartpole_termination
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> real = GymEnv(CARTPOLE_ENV_ID)
        >>> model = CADYWorldModel.from_preset("cartpole", 4, 1)
        >>> imagined = ModelEnv(model, real, cartpole_reward, cartpole_termination,
        ...                     initial_observations=lambda shape: torch.zeros(*shape, 4))
        >>> check_env_specs(imagined)
        >>> start = imagined.reset(TensorDict(batch_size=[8]))
        >>> imagined.rollout(5, auto_reset=False, break_when_any_done=False, tensordict=start).batch_size
        torch.Size([8, 5])
    """

    _supports_set_state = True

    def __init__(
        self,
        world_model: nn.Module,
        env: EnvBase,
        reward_fn: TransitionFn,
        termination_fn: TransitionFn | None = None,
        *,
        initial_observations: torch.Tensor | Callable[[torch.Size], torch.Tensor] | None = None,
        num_reset_samples: int = 256,
        obs_key: NestedKey = "observation",
        mask_key: NestedKey | None | str = "model",
        propagation: str = "sample",
        device=None,
    ) -> None:
        if not isinstance(env, EnvBase):
            raise TypeError(f"env must be a torchrl EnvBase to copy specs from, got {type(env).__name__}")
        if not callable(reward_fn):
            raise TypeError(
                f"reward_fn must be callable (obs, action, next_obs) -> reward, got {type(reward_fn).__name__}"
            )
        if termination_fn is not None and not callable(termination_fn):
            raise TypeError(f"termination_fn must be callable or None, got {type(termination_fn).__name__}")
        output_index = check_propagation(propagation)
        if device is None:
            tensor = next(iter(world_model.parameters()), None)
            tensor = tensor if tensor is not None else next(iter(world_model.buffers()), None)
            device = tensor.device if tensor is not None else torch.device("cpu")
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
        self.__dict__["predictor"] = as_world_model(self.world_model)  # the model itself or an adapter
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        self.obs_key = obs_key
        self.mask_key = getattr(self.predictor, "mask_key", None) if mask_key == "model" else mask_key
        self._output_index = output_index

        observation_spec = env.full_observation_spec_unbatched
        if obs_key not in observation_spec.keys(True, True):
            raise KeyError(f"the env has no observation {obs_key!r}; it has {list(observation_spec.keys(True, True))}")
        obs_spec = observation_spec[obs_key]
        if obs_spec.domain == "continuous":
            # A model's prediction may leave the real env's box: keep shape and dtype, drop the bounds.
            obs_spec = Unbounded(shape=obs_spec.shape, dtype=obs_spec.dtype, device=obs_spec.device)
        self.full_observation_spec = Composite({obs_key: obs_spec.clone()}, shape=()).to(self.device)
        self.full_action_spec = env.full_action_spec_unbatched.clone().to(self.device)
        self.full_reward_spec = env.full_reward_spec_unbatched.clone().to(self.device)
        self.full_done_spec = env.full_done_spec_unbatched.clone().to(self.device)
        if len(self.action_keys) != 1 or len(self.reward_keys) != 1:
            raise ValueError(
                f"ModelEnv needs one action and one reward key, got {self.action_keys} and {self.reward_keys}"
            )
        state_dim = observation_spec[obs_key].shape[-1]
        model_dims = (getattr(self.predictor, "state_dim", state_dim), getattr(self.predictor, "action_dim", None))
        action_dim = self.full_action_spec[self.action_key].shape[-1]
        if model_dims[0] != state_dim or model_dims[1] not in (None, action_dim):
            raise ValueError(
                f"the env has observation dim {state_dim} and action dim {action_dim}, "
                f"the world model expects {model_dims[0]} and {model_dims[1]}"
            )

        if isinstance(initial_observations, torch.Tensor):
            shape = list(initial_observations.shape)
            if len(shape) != 2 or shape[-1] != state_dim or not shape[0]:
                raise ValueError(f"initial_observations must be a non-empty [K, {state_dim}] tensor, got {shape}")
            initial_observations = initial_observations.to(self.device)
        elif initial_observations is not None and not callable(initial_observations):
            raise TypeError("initial_observations must be a tensor [K, n], a callable batch_shape -> obs, or None")
        self._initial_observations = initial_observations
        self.num_reset_samples = int(num_reset_samples)
        self.__dict__["_source_env"] = env  # not a submodule: the real env is not part of this one

    # --- reset --------------------------------------------------------------------------------
    def _draw_initial(self, batch: torch.Size) -> torch.Tensor:
        source = self._initial_observations
        if callable(source) and not isinstance(source, torch.Tensor):
            return torch.as_tensor(source(batch), device=self.device)
        if source is None:
            source = self._initial_observations = self._pool_from_env()
        index = torch.randint(source.shape[0], batch, device=self.device)
        return source[index]

    @torch.no_grad()
    def _pool_from_env(self) -> torch.Tensor:
        env, pool, count = self._source_env, [], 0
        while count < self.num_reset_samples:
            obs = env.reset().get(self.obs_key).reshape(-1, self.observation_spec[self.obs_key].shape[-1])
            pool.append(obs.to(self.device))
            count += obs.shape[0]
        return torch.cat(pool)[: self.num_reset_samples]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        given = tensordict.get(self.obs_key, None) if tensordict is not None else None
        if kwargs.get("set_state") and given is not None:
            obs = given.clone()
        else:
            obs = self._draw_initial(batch)
        dtype = self.observation_spec[self.obs_key].dtype
        return TensorDict({self.obs_key: obs.to(dtype)}, batch_size=batch, device=self.device)

    # --- step ---------------------------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, action = tensordict.get(self.obs_key), tensordict.get(self.action_key)
        mask = tensordict.get(self.mask_key, None) if self.mask_key is not None else None
        # Imagined steps are a rollout: a diverging state is the model's answer, not an input error.
        predict = getattr(self.predictor, "predict_unchecked", self.predictor.predict)
        out = predict(obs, action) if mask is None else predict(obs, action, mask)
        next_obs = out[self._output_index]
        batch = tensordict.batch_size
        reward_spec = self.full_reward_spec[self.reward_key]
        reward = torch.as_tensor(self.reward_fn(obs, action, next_obs)).to(reward_spec.dtype)
        reward = reward.reshape(*batch, *reward_spec.shape)
        if self.termination_fn is None:
            terminated = torch.zeros((*batch, 1), dtype=torch.bool, device=obs.device)
        else:
            terminated = torch.as_tensor(self.termination_fn(obs, action, next_obs)).bool().reshape(*batch, 1)
        out = TensorDict({self.obs_key: next_obs, self.reward_key: reward}, batch_size=batch, device=self.device)
        for key in self.done_keys:
            leaf = key if isinstance(key, str) else key[-1]
            spec = self.full_done_spec[key]
            if leaf in ("done", "terminated"):
                out.set(key, terminated.reshape(*batch, *spec.shape).to(spec.dtype))
            else:
                out.set(key, torch.zeros((*batch, *spec.shape), dtype=spec.dtype, device=obs.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        """No own generator: the model, the reset draws and the planners use torch's global RNG."""
