"""Model predictive path integral control on the shared MPC loop."""
from __future__ import annotations

import math

import torch
from tensordict.utils import NestedKey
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

    The arguments (world model, objective, action spec) and the shared keyword arguments
    (``horizon``, ``population``, ``iterations``, ``particles``, ``particle_reduction``,
    ``exploration_weight``, ``exploration_dims``, ``propagation``, keys, ``num_threads``) are
    :class:`~torchrl_cady.planners.MPCPlanner`'s.

    Keyword Args:
        inverse_temperature: gamma above, > 0. Default 0.9 (the paper).
        noise_std: sigma above, action units, > 0. Default 0.5 (tuned on the cartpole).
        noise_correlation: in ``[0, 1)``. Default 0.4 (the paper's beta 0.6, see above).
        plan_key: TensorDict key of the warm-start plan. Default ``"mppi_plan"``.
        **kwargs: the shared keyword arguments above.

    Example:
        Four envs planned at once, on a TensorDict world model (any one that writes
        ``("next", "observation")`` will do; ours are faster, with their own ``rollout``):

        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> step = TensorDictModule(lambda obs, action: obs + action, in_keys=["observation", "action"],
        ...                         out_keys=[("next", "observation")])
        >>> _ = torch.manual_seed(0)
        >>> planner = MPPIPlanner(step, lambda obs, action, next_obs: -(next_obs - 0.3).pow(2).sum(-1),
        ...                       action_spec=Bounded(-1.0, 1.0, shape=(2,)), population=500, horizon=3,
        ...                       iterations=5, inverse_temperature=50.0, noise_std=0.3)
        >>> td = planner(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))
        >>> td["action"].sub(0.3).abs().max().item() < 0.1
        True
    """

    def __init__(self, world_model: nn.Module, reward_fn: RewardFn, termination_fn: RewardFn | None = None,
                 action_spec=None, *, inverse_temperature: float = 0.9, noise_std: float | torch.Tensor = 0.5,
                 noise_correlation: float = 0.4, plan_key: NestedKey = "mppi_plan", **kwargs) -> None:
        if not (math.isfinite(float(inverse_temperature)) and float(inverse_temperature) > 0):
            raise ValueError(f"inverse_temperature must be positive and finite, got {inverse_temperature}")
        noise_std = torch.as_tensor(noise_std, dtype=torch.float32)
        if not (torch.isfinite(noise_std).all() and (noise_std > 0).all()):
            raise ValueError(f"noise_std must be positive and finite, got {noise_std.tolist()}")
        super().__init__(  # initial_std is set below in normalised units, once the base has read the bounds
            world_model, reward_fn, termination_fn, action_spec, initial_std=1.0, noise_correlation=noise_correlation,
            plan_key=plan_key, **kwargs,
        )
        self.inverse_temperature = float(inverse_temperature)
        self.noise_std = noise_std
        self.initial_std.copy_(noise_std.to(self.initial_std) / self.action_scale)

    def _refit(self, mean, std, actions, returns):
        best = returns.amax(-1, keepdim=True)
        zero = torch.zeros((), dtype=returns.dtype, device=returns.device)
        logits = torch.where(torch.isfinite(best), self.inverse_temperature * (returns - best), zero)
        weights = torch.exp(logits)
        weights = weights / weights.sum(-1, keepdim=True)
        return torch.einsum("nk,nkhp->nhp", weights, actions), std

    def extra_repr(self) -> str:
        return (
            f"{super().extra_repr()}, inverse_temperature={self.inverse_temperature}, "
            f"noise_std={self.noise_std.tolist()}, noise_correlation={self.noise_correlation}"
        )
