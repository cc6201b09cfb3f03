"""The cross-entropy method as PETS (mbrl-lib) runs it, on the shared MPC loop."""
from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torch import nn

from ..checks import check_number
from .base import MPCPlanner, RewardFn

__all__ = ["CEMPlanner"]


class CEMPlanner(MPCPlanner):
    """Cross-entropy-method MPC: refit the Gaussian to the elite candidates, smoothed by ``alpha``.

    Every call starts from the warm-start mean (the previous plan shifted one step, the middle
    of the box at an episode start) and the initial variance ``(high - low)^2 / 16`` (std a
    quarter of the range), as mbrl-lib does. Each iteration samples ``population`` sequences
    from the normal truncated at 2 std and clamped into the bounds, keeps the
    ``int(elite_ratio * population)`` best by return over ``particles`` rollouts, and blends
    ``mean = alpha * mean + (1 - alpha) * elite_mean`` and
    ``var = alpha * var + (1 - alpha) * elite_var`` (elite variance with ``1 / E``, so a single
    elite is allowed), with ``std >= min_std``. The first action of the final mean is executed.
    See :class:`~torchrl_cady.planners.MPCPlanner` for the loop, the keys and the scoring rules
    (terminating step keeps its reward, later steps count zero, NaN ranks last).

    Use it as the policy of a :class:`torchrl.collectors.Collector`; pass
    ``auto_register_policy_transforms=True`` so the collector appends the plan's
    :meth:`make_tensordict_primer` (and an ``InitTracker``), which resets the warm start at
    every episode start.

    The arguments (world model, objective, action spec) and the shared keyword arguments
    (``horizon``, ``population``, ``iterations``, ``particles``, ``particle_reduction``,
    ``exploration_weight``, ``exploration_dims``, ``noise_correlation``, ``propagation``, keys,
    ``num_threads``) are :class:`~torchrl_cady.planners.MPCPlanner`'s.

    Keyword Args:
        elite_ratio: fraction kept as elites; ``int(elite_ratio * population)`` must be >= 1.
            Default 0.1 (the paper).
        alpha: weight of the old statistics in the blend. Default 0.1 (the paper).
        min_std: floor of the sampling std, in action units. Default 0 (mbrl-lib).
        plan_key: TensorDict key of the warm-start plan. Default ``"cem_plan"``.
        **kwargs: the shared keyword arguments above.

    Example:
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> class Integrator(nn.Module):  # next_obs = obs + action
        ...     def predict(self, obs, action, mask=None):
        ...         return obs + action, obs + action, torch.zeros_like(obs)
        >>> reward = lambda obs, action, next_obs: -(next_obs - 0.3).pow(2).sum(-1)
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> planner = CEMPlanner(Integrator(), reward, action_spec=Bounded(-1.0, 1.0, shape=(2,)),
        ...                      population=200, horizon=3, iterations=5)
        >>> td = planner(TensorDict(observation=torch.zeros(2)))
        >>> td["action"].sub(0.3).abs().max().item() < 0.05, td["next", "cem_plan"].shape
        (True, torch.Size([3, 2]))
    """

    def __init__(self, world_model: nn.Module, reward_fn: RewardFn, termination_fn: RewardFn | None = None,
                 action_spec=None, *, elite_ratio: float = 0.1, alpha: float = 0.1, min_std: float = 0.0,
                 plan_key: NestedKey = "cem_plan", **kwargs) -> None:
        check_number("elite_ratio", elite_ratio, low=0.0, high=1.0, low_open=True)
        check_number("alpha", alpha, low=0.0, high=1.0, high_open=True)
        check_number("min_std", min_std, low=0.0)
        # Initial variance (high - low)^2 / 16 is std (high - low) / 4 = half-range / 2: 0.5 normalised.
        super().__init__(
            world_model, reward_fn, termination_fn, action_spec, initial_std=0.5, plan_key=plan_key, **kwargs
        )
        num_elites = int(elite_ratio * self.population)
        if num_elites < 1:
            raise ValueError(
                f"elite count int(elite_ratio * population) = int({elite_ratio} * {self.population}) = {num_elites}; "
                "it must be at least 1: raise elite_ratio or population"
            )
        self.num_elites, self.elite_ratio, self.alpha = num_elites, float(elite_ratio), float(alpha)
        self.min_std = float(min_std)
        self.register_buffer("min_std_normalized", self.min_std / self.action_scale)

    def _refit(self, mean, std, actions, returns):
        n_envs, _, horizon, p = actions.shape
        index = returns.topk(self.num_elites, dim=-1).indices
        elites = actions.gather(1, index[:, :, None, None].expand(n_envs, self.num_elites, horizon, p))
        elite_var, elite_mean = torch.var_mean(elites, dim=1, correction=0)
        mean = torch.lerp(elite_mean, mean, self.alpha)
        var = torch.lerp(elite_var, std * std, self.alpha)
        return mean, var.sqrt_().clamp_min_(self.min_std_normalized.to(var.dtype))

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, num_elites={self.num_elites}, alpha={self.alpha}, min_std={self.min_std}"
