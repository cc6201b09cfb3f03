"""Scoring candidate action sequences on a world model, apart from the optimiser that draws them.

The optimiser loop (:class:`~torchrl_cady.planners.MPCPlanner`) samples candidates and refits its
sampling distribution; :func:`score_candidates` says what each candidate is worth. It knows
nothing of the optimiser, and nothing of the model but its ``rollout``.

Conventions, said once:

- A candidate's return is the undiscounted sum of ``reward_fn`` over the horizon, for each of its
  ``particles`` rollouts; its score is their mean (or their maximum, ``particle_reduction="max"``),
  plus, with ``exploration_weight > 0``, a bonus for the particles' disagreement
  (:func:`particle_spread`).
- The step on which ``termination_fn`` first fires keeps the reward ``reward_fn`` gives it (for
  the cartpole that is ``0``, as in the env); every later step counts zero.
- A score that is NaN (or a reward that is NaN before termination) ranks last: it is ``-inf``;
  ``+inf`` becomes the dtype's largest finite value.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

__all__ = ["PARTICLE_REDUCTIONS", "particle_spread", "score_candidates"]

#: How a candidate's particle returns make its score (``MPCPlanner(particle_reduction=...)``).
PARTICLE_REDUCTIONS = ("mean", "max")

RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def score_candidates(
    world_model,
    reward_fn: RewardFn,
    termination_fn: RewardFn | None,
    actions: torch.Tensor,
    start: torch.Tensor,
    *,
    particles: int = 1,
    particle_reduction: str = "mean",
    exploration_weight: float = 0.0,
    exploration_dims: Sequence[int] | None = None,
    propagation: str = "sample",
) -> torch.Tensor:
    """Scores ``[N, K]`` of candidate action sequences ``[N, K, H, p]`` (action units).

    Args:
        world_model: anything with ``rollout(obs, actions, *, propagation=)`` (see
            :mod:`torchrl_cady.world_models.rollout`).
        reward_fn: batched ``reward_fn(obs, action, next_obs) -> [...]``.
        termination_fn: batched ``termination_fn(obs, action, next_obs) -> bool [...]``, or None.
        actions: the candidates of ``N`` envs, ``K`` each.
        start: the start state of every rollout ``[N * K * particles, n]`` (env ``i``'s state
            repeated for each of its candidates and particles).

    Keyword Args:
        particles: rollouts per candidate.
        particle_reduction: one of :data:`PARTICLE_REDUCTIONS`.
        exploration_weight: the weight of :func:`particle_spread` in the score (0: none).
        exploration_dims: the state entries of the spread (None: all).
        propagation: the rollout's ``"sample"`` or ``"mean"``.

    Returns:
        the scores ``[N, K]``, finite or ``-inf``.

    Raises:
        ValueError: ``reward_fn`` or ``termination_fn`` returning other than one value per transition.

    Example:
        >>> class Integrator(torch.nn.Module):
        ...     def rollout(self, obs, actions, *, propagation="sample"):
        ...         return torch.cat([obs[None], obs + actions.cumsum(0)])
        >>> actions = torch.tensor([[[[0.5], [0.5]], [[-1.0], [0.0]]]])  # one env, two candidates, H = 2
        >>> score_candidates(Integrator(), lambda o, a, n: n[..., 0], None, actions, torch.zeros(2, 1))
        tensor([[ 1.5000, -2.0000]])
    """
    n_envs, population, horizon, p = actions.shape
    rollouts = start.shape[0]
    raw = actions.permute(2, 0, 1, 3)  # [H, N, K, p], time-major
    if particles > 1:
        raw = raw.unsqueeze(3).expand(horizon, n_envs, population, particles, p)
    raw = raw.reshape(horizon, rollouts, p)
    states = world_model.rollout(start, raw, propagation=propagation)  # [H + 1, rollouts, n]
    before, after = states[:-1], states[1:]
    rewards = _as_steps("reward_fn", reward_fn(before, raw, after), horizon, rollouts)
    alive = None
    if termination_fn is not None:
        done = _as_steps("termination_fn", termination_fn(before, raw, after), horizon, rollouts).bool()
        # Alive before step t: no termination at any step < t. The terminating step keeps its reward.
        alive = torch.ones_like(done)
        alive[1:] = (~done[:-1]).cummin(0).values
        rewards = torch.where(alive, rewards, torch.zeros((), dtype=rewards.dtype, device=rewards.device))
    returns = rewards.sum(0).view(n_envs, population, particles)
    returns = returns.mean(-1) if particle_reduction == "mean" else returns.amax(-1)
    if exploration_weight > 0:
        returns = returns + exploration_weight * particle_spread(after, alive, n_envs, population, particles,
                                                                 exploration_dims)
    return torch.nan_to_num(returns, nan=-math.inf, posinf=torch.finfo(returns.dtype).max)


def particle_spread(after: torch.Tensor, alive: torch.Tensor | None, n_envs: int, population: int, particles: int,
                    dims: Sequence[int] | None = None) -> torch.Tensor:
    """``sum_t spread_t`` ``[N, K]``: ``spread_t = sqrt(sum_d var_j(s_{t,d}))``, the root of the summed
    variance over a candidate's particles ``j`` of the imagined entries ``d`` in ``dims``, counted
    while every particle is alive.

    Args:
        after: the imagined states ``[H, N * K * particles, n]`` after each step.
        alive: ``[H, N * K * particles]``, whether each rollout is alive before each step, or None.
        n_envs, population, particles: ``N``, ``K`` and the particles per candidate.
        dims: the state entries ``d`` (None: all).

    Returns:
        ``[N, K]`` in the entries' units.

    Example:
        >>> after = torch.tensor([[[0.0], [2.0]]])  # H = 1, one candidate of two particles
        >>> particle_spread(after, None, 1, 1, 2)
        tensor([[1.]])
    """
    horizon = after.shape[0]
    chosen = after if dims is None else after[..., dims]
    chosen = chosen.reshape(horizon, n_envs, population, particles, chosen.shape[-1])
    spread = chosen.var(-2, correction=0).sum(-1).sqrt()  # [H, N, K]
    if alive is not None:
        every = alive.reshape(horizon, n_envs, population, particles).all(-1)
        spread = torch.where(every, spread, torch.zeros((), dtype=spread.dtype, device=spread.device))
    return spread.sum(0)


def _as_steps(name: str, value: torch.Tensor, horizon: int, rollouts: int) -> torch.Tensor:
    value = torch.as_tensor(value)
    if value.numel() != horizon * rollouts:
        raise ValueError(
            f"{name} must return one value per transition, shape [...] = {[horizon, rollouts]} here, "
            f"got {list(value.shape)}"
        )
    return value.reshape(horizon, rollouts)
