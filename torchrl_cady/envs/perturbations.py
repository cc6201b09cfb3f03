"""Perturbations of the paper's robustness experiments, as torchrl transforms for any env.

- :class:`FrozenSensor` (Q2): from a given step on, chosen state variables of the observation
  keep their last observed value, like a disconnected sensor.
- :class:`ObservationNoise` (Q2): additive Gaussian noise on the observation, parameterised by
  its variance as the paper writes ``N(0, 0.05)`` (or by its standard deviation).
- :class:`ControlGain` (Q3): from a given step on, the env applies gains to the commanded
  controls, an intervention unknown to the model.

They compose with any env through :class:`~torchrl.envs.TransformedEnv` (and with each other in
a :class:`~torchrl.envs.Compose`), pass :func:`~torchrl.envs.utils.check_env_specs`, and reset
with the env (per batch element on a partial reset).

**Rewards come from the true state.** :class:`FrozenSensor` and :class:`ObservationNoise`
change only what is observed: the base env computes its reward, termination and ``info`` from
its own (true) state before the transform runs, so returns are those of the actions taken, not
of the perturbed observations. :class:`ControlGain` changes the dynamics themselves (the env
is stepped with the scaled controls) while the tensordict keeps the *commanded* ``action``, so
data collected under it records what the policy asked for, as a model that does not know about
the intervention would see it.

**Step counting.** :class:`FrozenSensor` and :class:`ControlGain` each keep their own step
counter in the tensordict, under a declared observation key (``"frozen_sensor_step"`` and
``"control_gain_step"`` by default, ``[*batch, 1]`` int64), exactly as torchrl's
:class:`~torchrl.envs.StepCounter` keeps ``"step_count"``: zero at reset, plus one per step.
Owning the counter makes them independent of where (or whether) a ``StepCounter`` sits in the
transform chain; two transforms in one env need distinct ``step_count_key`` values. The value a
frozen sensor holds is kept in the tensordict too (``"frozen_sensor_value"``), so the transforms
hold no hidden per-env state and a batched env resets each element on its own.

**Order in a chain.** Transforms act in the order given: ``Compose(FrozenSensor(...),
ObservationNoise(...))`` holds the true value and adds fresh noise on top every step (a stuck
reading seen through a noisy channel); the reverse order holds one noisy reading. The
step-scheduled transforms are meant for envs (they need ``_step`` / ``_reset``), not replay
buffers; :class:`ObservationNoise` also works as a plain module on a TensorDict.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["ControlGain", "FrozenSensor", "ObservationNoise"]


def _add_counter_spec(observation_spec: Composite, key: NestedKey) -> Composite:
    if key in observation_spec.keys(True, True):
        raise ValueError(
            f"the observation spec already has {key!r}: give each step-scheduled transform its own step_count_key"
        )
    observation_spec[key] = Bounded(
        low=0, high=torch.iinfo(torch.int64).max, shape=(*observation_spec.shape, 1), dtype=torch.int64,
        device=observation_spec.device,
    )
    return observation_spec


def _next_count(tensordict: TensorDictBase, key: NestedKey, owner: str) -> torch.Tensor:
    count = tensordict.get(key, None)
    if count is None:
        raise KeyError(f"{owner} counts steps in {key!r}, which the tensordict lacks: reset the env before stepping it")
    return count + 1


class FrozenSensor(Transform):
    """From step ``start_step`` on, state variable(s) ``index`` of the observation stop updating.

    With ``k = start_step``, the observations ``o_0 .. o_{k-1}`` (reset and the first ``k - 1``
    steps) are live; every later observation ``o_t``, ``t >= k``, shows ``o_{k-1}[index]`` in the
    frozen entries and the live values elsewhere. The paper freezes after 10% of a trial:
    ``start_step = floor(start_fraction * max_steps)``, e.g. step 20 of a 200-step trial. A reset
    unfreezes (per batch element). The reward and done flags are untouched.

    Args:
        index: the state variable(s) to freeze, an int or a sequence of ints (last dimension of
            the observation).
        start_step: first step whose observation is frozen (``>= 1``). Default
            ``floor(start_fraction * max_steps)`` (at least 1).
        start_fraction: used when ``start_step`` is None. Default 0.1.
        max_steps: the trial length, needed when ``start_step`` is None.

    Keyword Args:
        obs_key: the observation key. Default ``"observation"``.
        step_count_key: where this transform counts steps. Default ``"frozen_sensor_step"``.
        value_key: where the held value ``[*batch, len(index)]`` is kept. Default
            ``"frozen_sensor_value"``.

    Example:
        >>> import torchrl_cady.envs
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("torchrl_cady/ContinuousCartPole-v0"),
        ...                      FrozenSensor(2, max_steps=200))  # theta, frozen from step 20
        >>> env.transform.start_step
        20
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(30, lambda td: td.set("action", torch.full((1,), 0.1)))
        >>> theta = rollout["next", "observation"][:, 2]
        >>> bool((theta[19:] == theta[18]).all()), bool(theta[18] != theta[17])
        (True, True)
    """

    def __init__(
        self,
        index: int | Sequence[int],
        start_step: int | None = None,
        start_fraction: float = 0.1,
        max_steps: int | None = None,
        *,
        obs_key: NestedKey = "observation",
        step_count_key: NestedKey = "frozen_sensor_step",
        value_key: NestedKey = "frozen_sensor_value",
    ) -> None:
        indices = [index] if isinstance(index, int) else [int(i) for i in index]
        if not indices:
            raise ValueError("FrozenSensor needs at least one index to freeze")
        if start_step is None:
            if max_steps is None:
                raise ValueError("give start_step, or max_steps (and start_fraction) to derive it")
            if not 0.0 <= start_fraction <= 1.0:
                raise ValueError(f"start_fraction must lie in [0, 1], got {start_fraction}")
            start_step = max(1, math.floor(start_fraction * max_steps))
        if isinstance(start_step, bool) or int(start_step) != start_step or start_step < 1:
            raise ValueError(f"start_step must be an integer >= 1 (o_0 is always live), got {start_step!r}")
        super().__init__(in_keys=[obs_key], out_keys=[obs_key])
        self.obs_key, self.step_count_key, self.value_key = obs_key, step_count_key, value_key
        self.start_step = int(start_step)
        self.indices = indices
        self.register_buffer("_index", torch.tensor(indices, dtype=torch.long), persistent=False)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get(self.obs_key)
        tensordict_reset.set(
            self.step_count_key, torch.zeros((*tensordict_reset.batch_size, 1), dtype=torch.int64, device=obs.device)
        )
        tensordict_reset.set(self.value_key, obs[..., self._index].clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        count = _next_count(tensordict, self.step_count_key, type(self).__name__)
        obs = next_tensordict.get(self.obs_key)
        held = torch.where(count >= self.start_step, tensordict.get(self.value_key), obs[..., self._index])
        obs = obs.clone()
        obs[..., self._index] = held
        next_tensordict.set(self.obs_key, obs)
        next_tensordict.set(self.value_key, held)
        next_tensordict.set(self.step_count_key, count)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs_spec = observation_spec[self.obs_key]
        observation_spec = _add_counter_spec(observation_spec, self.step_count_key)
        observation_spec[self.value_key] = Unbounded(
            shape=(*obs_spec.shape[:-1], len(self.indices)), dtype=obs_spec.dtype, device=obs_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(index={self.indices}, start_step={self.start_step})"


class ObservationNoise(Transform):
    """Additive Gaussian noise ``N(0, variance)`` on the observation (at reset and every step).

    Only what is observed changes: reward and done come from the base env's true state. The
    observation spec loses its bounds (a noisy observation may leave them) and keeps its shape
    and dtype.

    Args:
        variance: the noise variance (the paper's ``N(0, 0.05)`` is ``variance=0.05``), a float or
            a per-dimension sequence / tensor.
        std: the standard deviation instead; give exactly one of ``variance`` and ``std``.

    Keyword Args:
        obs_key: the observation key. Default ``"observation"``.
        generator: a :class:`torch.Generator` to draw the noise from.
        seed: seed of a private generator (ignored when ``generator`` is given). Default None:
            the global torch RNG.

    Example:
        >>> from tensordict import TensorDict
        >>> noise = ObservationNoise(variance=0.05, seed=0)
        >>> noisy = noise(TensorDict(observation=torch.zeros(10000, 4), batch_size=[10000]))
        >>> round(noisy["observation"].var().item(), 2)
        0.05
    """

    def __init__(
        self,
        variance: float | Sequence[float] | torch.Tensor | None = None,
        std: float | Sequence[float] | torch.Tensor | None = None,
        *,
        obs_key: NestedKey = "observation",
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ) -> None:
        if (variance is None) == (std is None):
            raise ValueError("give exactly one of variance and std")
        if variance is not None:
            variance = torch.as_tensor(variance, dtype=torch.float32)
            if (variance < 0).any():
                raise ValueError(f"variance must be non-negative, got {variance.tolist()}")
            std = variance.sqrt()
        else:
            std = torch.as_tensor(std, dtype=torch.float32)
            if (std < 0).any():
                raise ValueError(f"std must be non-negative, got {std.tolist()}")
        super().__init__(in_keys=[obs_key], out_keys=[obs_key])
        self.obs_key = obs_key
        self.register_buffer("std", std.clone())
        self.generator = generator
        self.seed = seed

    @property
    def variance(self) -> torch.Tensor:
        """The noise variance (``std ** 2``)."""
        return self.std**2

    def _generator(self, device: torch.device) -> torch.Generator | None:
        if self.generator is None and self.seed is not None:
            self.generator = torch.Generator(device=device).manual_seed(self.seed)
        return self.generator

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(obs.shape, dtype=obs.dtype, device=obs.device, generator=self._generator(obs.device))
        return obs + noise * self.std.to(device=obs.device, dtype=obs.dtype)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.obs_key]
        if spec.domain == "continuous":
            observation_spec[self.obs_key] = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(variance={self.variance.tolist()}, keys={self.in_keys})"


class ControlGain(Transform):
    """From step ``start_step`` on, the env applies ``gains`` to the commanded controls.

    The action that reaches the base env at step ``t`` (counted from 0 at reset) is
    ``gains * action`` when ``t >= start_step`` and ``action`` before. The tensordict keeps the
    commanded action: the intervention is invisible in the data, as in the paper's Q3 (250
    nominal steps, then e.g. gains on ``v`` and ``omega``). The base env's own action handling
    (e.g. clipping to its bounds) applies to the scaled action.

    Args:
        gains: a scalar or one gain per action dimension.
        start_step: index of the first action that is scaled (``0`` scales every action).

    Keyword Args:
        action_key: the action key. Default ``"action"``.
        step_count_key: where this transform counts steps. Default ``"control_gain_step"``.

    Example:
        >>> import torchrl_cady.envs
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_cady.envs.cartpole import cartpole_dynamics
        >>> env = TransformedEnv(GymEnv("torchrl_cady/ContinuousCartPole-v0"), ControlGain(0.5, start_step=2))
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(3, lambda td: td.set("action", torch.full((1,), 0.8)))
        >>> rollout["action"].flatten().tolist()  # the commanded actions
        [0.800000011920929, 0.800000011920929, 0.800000011920929]
        >>> applied = cartpole_dynamics(rollout["observation"][2], torch.tensor([0.4]))
        >>> torch.allclose(rollout["next", "observation"][2], applied)
        True
    """

    def __init__(
        self,
        gains: float | Sequence[float] | torch.Tensor,
        start_step: int = 0,
        *,
        action_key: NestedKey = "action",
        step_count_key: NestedKey = "control_gain_step",
    ) -> None:
        gains = torch.as_tensor(gains, dtype=torch.float32)
        if gains.dim() > 1 or not torch.isfinite(gains).all():
            raise ValueError(f"gains must be a finite scalar or one gain per action dimension, got {gains.tolist()}")
        if isinstance(start_step, bool) or int(start_step) != start_step or start_step < 0:
            raise ValueError(f"start_step must be an integer >= 0, got {start_step!r}")
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key, self.step_count_key = action_key, step_count_key
        self.start_step = int(start_step)
        self.register_buffer("gains", gains.clone())

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            return tensordict
        count = _next_count(tensordict, self.step_count_key, type(self).__name__) - 1
        gains = self.gains.to(device=action.device, dtype=action.dtype)
        scale = torch.where(count >= self.start_step, gains, torch.ones_like(gains))
        tensordict.set(self.action_key, action * scale)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        zeros = torch.zeros((*tensordict_reset.batch_size, 1), dtype=torch.int64, device=tensordict_reset.device)
        tensordict_reset.set(self.step_count_key, zeros)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.step_count_key, _next_count(tensordict, self.step_count_key, type(self).__name__))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return _add_counter_spec(observation_spec, self.step_count_key)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gains={self.gains.tolist()}, start_step={self.start_step})"
