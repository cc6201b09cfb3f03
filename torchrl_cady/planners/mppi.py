"""Model predictive path integral control on the shared MPC loop."""
from __future__ import annotations

import math

import torch
from torch import nn

from .base import MPCPlanner, RewardFn

__all__ = ["MPPIPlanner"]


class MPPIPlanner(MPCPlanner):
    """MPPI: the new mean is the return-weighted average of the sampled sequences.

    Each iteration samples ``population`` sequences ``clamp(mean + noise_std * eps)`` with the
    time-correlated noise of :class:`~torchrl_cady.planners.MPCPlanner` (``eps_t =
    noise_correlation * eps_{t-1} + sqrt(1 - noise_correlation^2) * w_t``, ``w`` standard normal
    truncated at 2), scores them, and sets ``mean = sum_k w_k a_k`` with
    ``w = softmax(inverse_temperature * (R - max R))`` over the population (the maximum is
    subtracted before exponentiating, so large returns cannot overflow; candidates at ``-inf``
    get weight zero, and if every return is ``-inf`` the weights are uniform). The noise std
    stays fixed; the mean is warm-started from the previous plan shifted one step.

    How the parameters map to the paper (gamma 0.9, sigma 0.01, beta 0.6) and to mbrl-lib:

    - ``inverse_temperature`` is the paper's / mbrl-lib's ``gamma``: weights ``exp(gamma (R -
      max R))``. It scales *returns*, so it depends on the reward scale; it is not a discount.
    - ``noise_std`` is sigma, the std of the exploration noise in action units (the paper's
      ``N(0, sigma^2)``). Note that mbrl-lib draws ``var = sigma^2`` but then smooths the
      *unscaled* unit noise, so there sigma has no effect and the noise scale is set by beta
      alone. ``0.01`` was tuned for another robot; for the cartpole in ``[-1, 1]``
      use a few tenths.
    - ``noise_correlation`` is the lag-one correlation of the noise. mbrl-lib's beta low-passes
      the whole action, ``a_t = beta (mu_t + eps_t) + (1 - beta) a_{t-1}``, so beta weights the
      *new* sample there; the comparable correlation here is ``1 - beta`` (0.4 for beta 0.6).

    See :class:`~torchrl_cady.planners.MPCPlanner` for keys and scoring, and
    :class:`~torchrl_cady.planners.CEMPlanner` for use with a collector.

    Args:
        world_model: a model with ``predict(obs, action, mask=None)``, or a TensorDict world model.
        reward_fn: batched ``reward_fn(obs, action, next_obs) -> [...]``, maximised.
        termination_fn: optional batched ``termination_fn(obs, action, next_obs) -> bool [...]``.
        action_spec: the env's bounded action spec (``env.action_spec``).

    Keyword Args:
        population: candidates per iteration (>= 2). Default 500.
        iterations: refits per action. Default 5.
        horizon: planned steps. Default 15.
        inverse_temperature: gamma above, > 0. Default 0.9 (the paper).
        noise_std: sigma above, action units, > 0. Default 0.5 (tuned on the cartpole).
        noise_correlation: in ``[0, 1)``. Default 0.4 (the paper's beta 0.6, see above).
        particles: model rollouts per candidate. Default 1.
        plan_key: TensorDict key of the warm-start plan. Default ``"mppi_plan"``.
        **kwargs: ``propagation``, keys and ``num_threads``, see
            :class:`~torchrl_cady.planners.MPCPlanner`.

    Example:
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> class Integrator(nn.Module):  # next_obs = obs + action
        ...     def predict(self, obs, action, mask=None):
        ...         return obs + action, obs + action, torch.zeros_like(obs)
        >>> reward = lambda obs, action, next_obs: -(next_obs - 0.3).pow(2).sum(-1)
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> planner = MPPIPlanner(Integrator(), reward, action_spec=Bounded(-1.0, 1.0, shape=(2,)),
        ...                       population=500, horizon=3, iterations=5, inverse_temperature=50.0,
        ...                       noise_std=0.3)
        >>> td = planner(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))
        >>> td["action"].sub(0.3).abs().max().item() < 0.1
        True
    """

    def __init__(
        self,
        world_model: nn.Module,
        reward_fn: RewardFn,
        termination_fn: RewardFn | None = None,
        action_spec=None,
        *,
        population: int = 500,
        iterations: int = 5,
        horizon: int = 15,
        inverse_temperature: float = 0.9,
        noise_std: float | torch.Tensor = 0.5,
        noise_correlation: float = 0.4,
        particles: int = 1,
        plan_key="mppi_plan",
        **kwargs,
    ) -> None:
        if not (math.isfinite(float(inverse_temperature)) and float(inverse_temperature) > 0):
            raise ValueError(f"inverse_temperature must be positive and finite, got {inverse_temperature}")
        noise_std = torch.as_tensor(noise_std, dtype=torch.float32)
        if not (torch.isfinite(noise_std).all() and (noise_std > 0).all()):
            raise ValueError(f"noise_std must be positive and finite, got {noise_std.tolist()}")
        super().__init__(
            world_model,
            reward_fn,
            termination_fn,
            action_spec,
            horizon=horizon,
            population=population,
            iterations=iterations,
            particles=particles,
            initial_std=1.0,  # set below in normalised units, once the base has read the bounds
            noise_correlation=noise_correlation,
            plan_key=plan_key,
            **kwargs,
        )
        self.inverse_temperature = float(inverse_temperature)
        self.noise_std = noise_std
        self.initial_std.copy_(noise_std.to(self.initial_std) / self.action_scale)

    def _refit(self, mean, std, actions, returns):
        best = returns.amax(-1, keepdim=True)
        logits = torch.where(
            torch.isfinite(best), self.inverse_temperature * (returns - best), torch.zeros((), dtype=returns.dtype, device=returns.device)
        )
        weights = torch.exp(logits)
        weights = weights / weights.sum(-1, keepdim=True)
        return torch.einsum("nk,nkhp->nhp", weights, actions), std

    def extra_repr(self) -> str:
        return (
            f"{super().extra_repr()}, inverse_temperature={self.inverse_temperature}, "
            f"noise_std={self.noise_std.tolist()}, noise_correlation={self.noise_correlation}"
        )
