"""The sampling-based MPC loop that :class:`~torchrl_cady.planners.CEMPlanner` and
:class:`~torchrl_cady.planners.MPPIPlanner` share.

A planner keeps a Gaussian over action sequences ``[horizon, action_dim]``. Each iteration it
samples a population of sequences, has them scored (:func:`~torchrl_cady.planners.score_candidates`)
and refits the Gaussian; subclasses differ only in that refit (:meth:`MPCPlanner._refit`). After
the last iteration the first action of the mean is executed and the mean, shifted by one step, is
written back to the TensorDict as the warm start of the next call.

Conventions, said once:

- Action sequences live in *normalised* coordinates inside the planner: ``u = (a - mid) / half``
  with ``mid = (high + low) / 2`` and ``half = (high - low) / 2``, so the bounds are ``[-1, 1]``
  and ``u = 0`` is the middle of the box. The stored plan uses these coordinates, which is why
  an all-zero plan (what the TensorDict primer writes at reset) means "no warm start".
- Scores follow :mod:`torchrl_cady.planners.scoring`'s rules (termination, particles, NaN ranks
  last).
- Inputs follow the NaN/inf and dtype policy of :mod:`torchrl_cady.checks`: the observation and
  the warm-start plan are checked once per call (NaN or inf is a ``ValueError`` naming the
  entries: batch index and variable names where the model has them) and cast to the model's
  dtype; the imagined rollouts are never checked.
- A planner times itself: ``MPCPlanner.timings`` counts every :meth:`~MPCPlanner.plan` call
  (one action for every env of the batch) and its wall milliseconds, measured on the host with no
  synchronisation added (on a GPU, the last kernels may still run when the observation is there too).
"""
from __future__ import annotations

import abc
import contextlib
import itertools
import math
import time
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from ..checks import as_dtype, check_finite, check_number
from ..world_models.rollout import as_world_model, check_propagation
from .diagnostics import PlannerTimings, TieCounter
from .scoring import PARTICLE_REDUCTIONS, RewardFn, score_candidates

__all__ = ["MPCPlanner", "action_bounds"]

# Bounds of the standard normal truncated at two standard deviations, as CDF values mapped to
# [-1, 1]: sqrt(2) * erfinv(u * _TRUNC) with u ~ U(-1, 1) is N(0, 1) truncated to [-2, 2].
_TRUNC = math.erf(2.0 / math.sqrt(2.0))


def action_bounds(action_spec, action_key: NestedKey = "action") -> tuple[torch.Tensor, torch.Tensor]:
    """Finite ``(low, high)`` bounds ``[action_dim]`` from a bounded torchrl action spec.

    Accepts the leaf spec (``env.action_spec``) or a Composite holding ``action_key``
    (``env.full_action_spec``); leading batch dimensions (a batched env) must have equal bounds.

    Args:
        action_spec: the spec.
        action_key: its key inside a Composite.

    Returns:
        ``(low, high)``, float32 ``[action_dim]``.

    Raises:
        TypeError: no spec.
        KeyError: a Composite without ``action_key``.
        ValueError: unbounded, infinite, inverted or batch-dependent bounds.

    Example:
        >>> from torchrl.data import Bounded
        >>> action_bounds(Bounded(-2.0, 2.0, shape=(3, 1)))  # e.g. three batched envs
        (tensor([-2.]), tensor([2.]))
    """
    if action_spec is None:
        raise TypeError("action_spec is required: pass the env's action spec (its bounds are the planner's box)")
    if hasattr(action_spec, "keys") and not hasattr(getattr(action_spec, "space", None), "low"):
        if action_key not in action_spec.keys(True, True):
            raise KeyError(f"the action spec has no entry {action_key!r}; it has {list(action_spec.keys(True, True))}")
        action_spec = action_spec[action_key]
    space = getattr(action_spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        raise ValueError(
            f"the planner needs a bounded action spec (space.low / space.high), got {type(action_spec).__name__}"
        )
    low, high = torch.as_tensor(low), torch.as_tensor(high)
    if low.dim() == 0:
        raise ValueError("the action spec must have at least one dimension (shape [..., action_dim])")
    low, high = low.reshape(-1, low.shape[-1]), high.reshape(-1, high.shape[-1])
    if not (torch.equal(low, low[:1].expand_as(low)) and torch.equal(high, high[:1].expand_as(high))):
        raise ValueError("action bounds differ across the env batch; one planner needs one action box")
    low, high = low[0].float(), high[0].float()
    huge = torch.finfo(torch.float32).max / 2  # torchrl's Unbounded spec reports +-float max
    finite = torch.isfinite(low).all() and torch.isfinite(high).all()
    if not finite or low.abs().max() > huge or high.abs().max() > huge:
        raise ValueError(
            f"the planner needs a bounded action spec (finite bounds), got low={low.tolist()} high={high.tolist()}"
        )
    if not (high > low).all():
        raise ValueError(f"action bounds must satisfy high > low, got low={low.tolist()} high={high.tolist()}")
    return low, high


def _positive_int(name: str, value, minimum: int = 1) -> int:
    return check_number(name, value, low=minimum, integer=True)


class MPCPlanner(TensorDictModuleBase, metaclass=abc.ABCMeta):
    """Sampling-based MPC on a world model: the loop :class:`CEMPlanner` and :class:`MPPIPlanner` share.

    A TensorDict module: it reads ``observation`` ``[*B, n]`` and the warm-start plan
    ``plan_key`` ``[*B, horizon, p]`` (absent or zero: no warm start; ``is_init`` True: reset),
    and writes ``action`` ``[*B, p]`` and ``("next", plan_key)``, the new plan shifted by one
    step. Every batch element (one per env) is planned in the same call: ``B x population x
    particles`` trajectories go through the model together, one model call per imagined step.

    Per iteration, the whole horizon of noise is drawn in one call (``w`` standard normal
    truncated at ``+-2``, then correlated in time by ``noise_correlation`` ``c``:
    ``eps_0 = w_0``, ``eps_t = c eps_{t-1} + sqrt(1 - c^2) w_t``, so every ``eps_t`` keeps unit
    variance and ``corr(eps_t, eps_{t+k}) = c^k``), candidates are ``clamp(mean + std * eps)``
    in the box, and the candidates are rolled out by the world model's own
    ``rollout(obs, actions, propagation=)`` (see :mod:`torchrl_cady.world_models.rollout`): how
    the model steps (masks, members, fused kernels) is the model's business, not the planner's.

    Planning runs on the device of the model (the planner's buffers follow it, and
    ``planner.to(device)`` moves both); observations may come from another device, and the
    action and plan are returned on theirs. On CPU it runs on ``num_threads`` threads.

    Subclasses implement :meth:`_refit` and add their own hyperparameters; the shared ones
    (below) are documented and validated here, once. ``timings`` (a :class:`PlannerTimings`)
    holds the number of :meth:`plan` calls and their wall milliseconds; ``planner.timings.reset()``
    starts a new count. ``ties`` (a :class:`TieCounter`) says how flat the objective was: the
    fraction of candidates scoring the same as the best, per refit.

    Args:
        world_model: a module with ``rollout`` (our world models) or only
            ``predict(obs, action, mask=None) -> (next_obs, loc, scale)``, or any TensorDict module
            reading ``observation`` / ``action`` and writing ``("next", "observation")`` (through
            :class:`~torchrl_cady.world_models.TensorDictPredictor`, slower).
        reward_fn: batched objective ``reward_fn(obs, action, next_obs) -> [...]``.
        termination_fn: optional batched ``termination_fn(obs, action, next_obs) -> bool [...]``.
        action_spec: the env's (bounded) action spec; the bounds are its ``space.low/high``.

    Keyword Args:
        horizon: planned steps. Default 15.
        population: candidates per iteration (>= 2). Default 500 (the PETS tutorial's).
        iterations: refits of the sampling distribution per action. Default 5.
        particles: model rollouts per candidate, scored by their mean return. Default 1.
        particle_reduction: how a candidate's particle returns make its score: ``"mean"`` (the
            default) or ``"max"`` (the best particle's, optimism: with an ensemble whose particles
            keep their member, PETS's ``"tsinf"`` or CADY's ``member_propagation="tsinf"`` with
            ``particles`` a multiple of the members, the candidate is scored by its most
            optimistic member, so plans the members disagree on are tried).
        exploration_weight: ``w >= 0``, the weight of a bonus for where the particles disagree
            (default 0: none): a candidate's score gains ``w`` times the particles' spread
            (:func:`~torchrl_cady.planners.particle_spread`, in the units of the entries
            chosen). Needs ``particles >= 2``. With an ensemble whose particles keep their member
            (``tsinf``) and ``propagation="mean"`` the spread is the members' disagreement alone.
        exploration_dims: the state entries ``d`` of the bonus (indices into the observation);
            ``None`` (the default) takes them all.
        initial_std: std of the sampling Gaussian at the start of a call, in normalised units
            (fraction of the half-range), shape ``[p]`` or scalar.
        noise_correlation: ``c`` above, in ``[0, 1)``; ``0`` gives independent steps.
        propagation: ``"sample"`` (default) rolls out the model's sampled next state,
            ``"mean"`` its predictive mean.
        obs_key, action_key, plan_key, init_key: TensorDict keys.
        num_threads: CPU threads while planning (torch's setting is restored afterwards), because
            the many small tensors of a rollout run fastest on one. ``None`` keeps torch's
            setting. Default 1.

    Example:
        A random-shooting planner, to show the one method a planner overrides: keep the best
        candidate, sample around it with the same std.

        >>> from torchrl.data import Bounded
        >>> class RandomShooting(MPCPlanner):
        ...     def _refit(self, mean, std, actions, returns):
        ...         return actions[torch.arange(len(actions)), returns.argmax(-1)], std
        >>> class Integrator(nn.Module):
        ...     def predict(self, obs, action, mask=None):
        ...         return obs + action, obs + action, torch.zeros_like(obs)
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> planner = RandomShooting(Integrator(), lambda o, a, n: -(n - 0.5).pow(2).sum(-1), None,
        ...                          Bounded(-1.0, 1.0, shape=(1,)), horizon=2, population=64, iterations=3)
        >>> action, plan = planner.plan(torch.zeros(1))
        >>> abs(action.item() - 0.5) < 0.1, plan.shape
        (True, torch.Size([2, 1]))
    """

    def __init__(
        self,
        world_model: nn.Module,
        reward_fn: RewardFn,
        termination_fn: RewardFn | None = None,
        action_spec=None,
        *,
        horizon: int = 15,
        population: int = 500,
        iterations: int = 5,
        particles: int = 1,
        particle_reduction: str = "mean",
        exploration_weight: float = 0.0,
        exploration_dims: Sequence[int] | None = None,
        initial_std: float | torch.Tensor = 0.5,
        noise_correlation: float = 0.0,
        propagation: str = "sample",
        obs_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        plan_key: NestedKey = "plan",
        init_key: NestedKey | None = "is_init",
        num_threads: int | None = 1,
    ) -> None:
        super().__init__()
        self.horizon = _positive_int("horizon", horizon)
        self.population = _positive_int("population", population, 2)
        self.iterations = _positive_int("iterations", iterations)
        self.particles = _positive_int("particles", particles)
        if particle_reduction not in PARTICLE_REDUCTIONS:
            raise ValueError(f"particle_reduction must be one of {PARTICLE_REDUCTIONS}, got {particle_reduction!r}")
        self.particle_reduction = particle_reduction
        self.exploration_weight = float(check_number("exploration_weight", exploration_weight, low=0.0))
        if self.exploration_weight > 0 and self.particles < 2:
            raise ValueError(f"exploration_weight > 0 needs particles >= 2 (the bonus is the particles' spread), "
                             f"got particles={self.particles}")
        if not callable(reward_fn):
            raise TypeError(
                f"reward_fn must be callable (obs, action, next_obs) -> reward, got {type(reward_fn).__name__}"
            )
        if termination_fn is not None and not callable(termination_fn):
            raise TypeError(f"termination_fn must be callable or None, got {type(termination_fn).__name__}")
        if not 0.0 <= float(noise_correlation) < 1.0:
            raise ValueError(f"noise_correlation must lie in [0, 1), got {noise_correlation}")
        check_propagation(propagation)
        self.world_model = world_model
        # not a second submodule: it is the world model itself, or an adapter around it
        self.__dict__["predictor"] = as_world_model(world_model)
        self.reward_fn, self.termination_fn = reward_fn, termination_fn
        self.obs_key, self.action_key, self.plan_key, self.init_key = obs_key, action_key, plan_key, init_key
        self.propagation = propagation
        self.noise_correlation = float(noise_correlation)
        self.num_threads = None if num_threads is None else _positive_int("num_threads", num_threads)

        low, high = action_bounds(action_spec, action_key)
        self.action_dim = low.numel()
        model_action_dim = getattr(self.predictor, "action_dim", None)
        if model_action_dim is not None and int(model_action_dim) != self.action_dim:
            raise ValueError(
                f"the action spec has {self.action_dim} action dimension(s) but the world model "
                f"expects {model_action_dim}"
            )
        self.state_dim = getattr(self.predictor, "state_dim", None)
        self.exploration_dims = self._exploration_dims(exploration_dims)
        self.action_dtype = getattr(action_spec, "dtype", None) or torch.float32
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.register_buffer("action_mid", (high + low) / 2)
        self.register_buffer("action_scale", (high - low) / 2)
        initial_std = torch.as_tensor(initial_std, dtype=torch.float32).expand(self.action_dim).clone()
        if not (torch.isfinite(initial_std).all() and (initial_std > 0).all()):
            raise ValueError(f"the initial sampling std must be positive and finite, got {initial_std.tolist()}")
        self.register_buffer("initial_std", initial_std)
        # eps = L @ w over time: L[t, s] = c^(t - s) * (1 if s == 0 else sqrt(1 - c^2)) for s <= t.
        c, steps = self.noise_correlation, torch.arange(self.horizon)
        lag = (steps[:, None] - steps[None, :]).float()
        filt = torch.where(lag >= 0, c ** lag.clamp_min(0), torch.zeros(()))
        filt[:, 1:] *= math.sqrt(1.0 - c * c)
        self.register_buffer("noise_filter", filt)

        model_tensor = next(iter(world_model.parameters()), None)
        model_tensor = model_tensor if model_tensor is not None else next(iter(world_model.buffers()), None)
        if model_tensor is not None:  # plan where the model lives
            for name in ("action_low", "action_high", "action_mid", "action_scale", "initial_std", "noise_filter"):
                setattr(self, name, getattr(self, name).to(model_tensor.device))
        plan = plan_key if isinstance(plan_key, tuple) else (plan_key,)
        self.in_keys = [obs_key, plan_key] + ([init_key] if init_key is not None else [])
        self.out_keys = [action_key, ("next", *plan)]
        self.timings = PlannerTimings()
        self.ties = TieCounter()

    def _exploration_dims(self, dims) -> list[int] | None:
        if dims is None:
            return None
        dims = [int(check_number("exploration_dims entry", d, low=0, integer=True)) for d in dims]
        if not dims or len(set(dims)) != len(dims):
            raise ValueError(f"exploration_dims must be distinct state indices (at least one), got {dims}")
        if self.state_dim is not None and max(dims) >= self.state_dim:
            raise ValueError(f"exploration_dims {dims} index past the state's {self.state_dim} entries")
        return dims

    # --- the part that differs between planners ---------------------------------------------
    @abc.abstractmethod
    def _refit(
        self, mean: torch.Tensor, std: torch.Tensor, actions: torch.Tensor, returns: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The next sampling Gaussian ``(mean, std)`` ``[N, H, p]`` from candidates ``[N, K, H, p]``
        (normalised, in bounds) and their returns ``[N, K]`` (finite or ``-inf``)."""

    # --- TensorDict boundary --------------------------------------------------------------------
    def make_tensordict_primer(self):
        """A :class:`~torchrl.envs.TensorDictPrimer` declaring the plan ``[horizon, action_dim]``.

        At every (partial) reset it writes the all-zero plan, i.e. no warm start, so each
        episode plans from scratch. ``Collector(..., auto_register_policy_transforms=True)``
        appends it (with an ``InitTracker``) automatically; otherwise append it yourself.
        Without it (and without ``is_init``) the plan is still carried from step to step through
        ``("next", plan_key)``, but a finished episode's plan leaks into the next one.

        Example:
            >>> from torchrl.data import Bounded
            >>> from torchrl.envs import GymEnv, TransformedEnv
            >>> from torchrl_cady.envs.cartpole import CARTPOLE_ENV_ID, cartpole_reward
            >>> from torchrl_cady.planners import CEMPlanner
            >>> from torchrl_cady.world_models import CADYWorldModel
            >>> env = GymEnv(CARTPOLE_ENV_ID)
            >>> planner = CEMPlanner(CADYWorldModel.from_preset("cartpole", 4, 1), cartpole_reward, None,
            ...                      env.action_spec, horizon=5)
            >>> env = TransformedEnv(env, planner.make_tensordict_primer())
            >>> env.reset()["cem_plan"].abs().sum().item()
            0.0
        """
        from torchrl.data import Bounded
        from torchrl.envs import TensorDictPrimer

        spec = Bounded(-1.0, 1.0, shape=(self.horizon, self.action_dim), dtype=torch.float32,
                       device=self.action_low.device)
        return TensorDictPrimer({self.plan_key: spec}, expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.obs_key, None)
        if obs is None:
            raise KeyError(
                f"{type(self).__name__} reads the observation from {self.obs_key!r}, which the tensordict lacks; "
                f"it has {list(tensordict.keys(True, True))}"
            )
        batch = tensordict.batch_size
        if obs.shape[:-1] != batch:
            raise ValueError(f"observation {list(obs.shape)} does not match the tensordict batch size {list(batch)}")
        plan = tensordict.get(self.plan_key, None)
        if plan is not None and self.init_key is not None:
            is_init = tensordict.get(self.init_key, None)
            if is_init is not None:
                zero = torch.zeros((), dtype=plan.dtype, device=plan.device)
                plan = torch.where(is_init.reshape(*batch, 1, 1).bool(), zero, plan)
        action, next_plan = self.plan(obs, plan)
        tensordict.set(self.action_key, action)
        tensordict.set(("next", *((self.plan_key,) if isinstance(self.plan_key, str) else self.plan_key)), next_plan)
        return tensordict

    # --- tensor-level planning ------------------------------------------------------------------
    def plan(self, obs: torch.Tensor, plan: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Plan from observations ``[*B, n]``; returns ``(action [*B, p], next_plan [*B, H, p])``.

        ``plan`` is the warm start in normalised coordinates (``None`` or zeros: the middle of
        the box); ``next_plan`` is the optimised mean shifted by one step, its last step zero.
        The call's wall time is added to ``timings``.
        """
        started = time.perf_counter()
        batch = obs.shape[:-1]
        if self.state_dim is not None and obs.shape[-1] != self.state_dim:
            raise ValueError(f"observation must end in dimension {self.state_dim}, got shape {list(obs.shape)}")
        expected = (*batch, self.horizon, self.action_dim)
        if plan is not None and tuple(plan.shape) != expected:
            raise ValueError(f"plan {self.plan_key!r} must have shape {list(expected)}, got {list(plan.shape)}")
        dtype = self._model_dtype()
        self._check_observation(as_dtype("observation", obs, dtype))
        if plan is not None:
            check_finite(f"plan {self.plan_key!r}", as_dtype(f"plan {self.plan_key!r}", plan, dtype))
        device = self.action_low.device  # the planner's (and its model's) device, not the env's
        with torch.inference_mode(), self._threads(device):
            n_envs = math.prod(batch)
            obs_flat = obs.reshape(n_envs, obs.shape[-1]).to(device, dtype)
            shape = (n_envs, self.horizon, self.action_dim)
            if plan is None:
                mean = torch.zeros(shape, dtype=dtype, device=device)
            else:
                mean = plan.reshape(shape).to(device, dtype).clamp(-1.0, 1.0)
            std = self.initial_std.to(dtype).expand(shape)
            mean = self._optimize(obs_flat, mean, std)
            action = (self.action_mid + self.action_scale * mean[:, 0]).clamp(self.action_low, self.action_high)
            next_plan = torch.cat([mean[:, 1:], mean.new_zeros(n_envs, 1, self.action_dim)], 1).clamp_(-1.0, 1.0)
        action = action.to(obs.device, self.action_dtype).reshape(*batch, self.action_dim).clone()
        next_plan = next_plan.to(obs.device, torch.float32).reshape(expected).clone()
        self.timings.add(1000.0 * (time.perf_counter() - started))
        return action, next_plan

    def score(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Returns ``[*B, K]`` of given action sequences ``[*B, K, horizon, p]`` (action units).

        The planner's own scoring (``particles`` rollouts each, termination and NaN rules, the
        exploration bonus when ``exploration_weight > 0``); the actions are clamped into the
        bounds first, as the planner's candidates are.
        """
        batch = obs.shape[:-1]
        if actions.shape[:-3] != batch or tuple(actions.shape[-2:]) != (self.horizon, self.action_dim):
            raise ValueError(
                f"actions must have shape [*B, K, {self.horizon}, {self.action_dim}] with B = {list(batch)}, "
                f"got {list(actions.shape)}"
            )
        dtype = self._model_dtype()
        self._check_observation(as_dtype("observation", obs, dtype))
        check_finite("actions", as_dtype("actions", actions, dtype))
        device = self.action_low.device
        with torch.inference_mode(), self._threads(device):
            n_envs, population = math.prod(batch), actions.shape[-3]
            obs_flat = obs.reshape(n_envs, obs.shape[-1]).to(device, dtype)
            actions = actions.reshape(n_envs, population, self.horizon, self.action_dim).to(device, obs_flat.dtype)
            normalised = ((actions - self.action_mid) / self.action_scale).clamp(-1.0, 1.0)
            returns = self._evaluate(normalised, self._start_states(obs_flat, population))
        return returns.reshape(*batch, population).to(obs.device).clone()

    def _model_dtype(self) -> torch.dtype:
        """The world model's floating dtype (float32 for a model without floating tensors)."""
        for tensor in itertools.chain(self.world_model.parameters(), self.world_model.buffers()):
            if tensor.is_floating_point():
                return tensor.dtype
        return torch.float32

    @contextlib.contextmanager
    def _threads(self, device: torch.device):
        """Run with ``num_threads`` CPU threads, restoring torch's setting afterwards."""
        previous = torch.get_num_threads()
        if self.num_threads is None or device.type != "cpu" or previous == self.num_threads:
            yield
            return
        torch.set_num_threads(self.num_threads)
        try:
            yield
        finally:
            torch.set_num_threads(previous)

    def _start_states(self, obs: torch.Tensor, population: int) -> torch.Tensor:
        """Start states ``[N * K * particles, n]``: every candidate and particle of env ``i``."""
        return obs.repeat_interleave(population * self.particles, 0)

    def _optimize(self, obs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        start = self._start_states(obs, self.population)  # built once, shared by every iteration
        for _ in range(self.iterations):
            actions = self._sample(mean, std)
            returns = self._evaluate(actions, start)
            self.ties.add(returns)
            mean, std = self._refit(mean, std, actions, returns)
        return mean

    def _sample(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        n_envs, horizon, p = mean.shape
        u = torch.rand(n_envs, self.population, horizon, p, dtype=mean.dtype, device=mean.device)
        noise = u.mul_(2 * _TRUNC).sub_(_TRUNC).erfinv_().mul_(math.sqrt(2.0))
        if self.noise_correlation > 0:
            noise = torch.einsum("ts,nksp->nktp", self.noise_filter.to(noise.dtype), noise)
        return noise.mul_(std.unsqueeze(1)).add_(mean.unsqueeze(1)).clamp_(-1.0, 1.0)

    def _evaluate(self, actions: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Scores ``[N, K]`` of normalised candidates ``[N, K, H, p]`` from the start states ``start``
        ``[N * K * particles, n]`` (:func:`~torchrl_cady.planners.score_candidates`)."""
        return score_candidates(
            self.predictor, self.reward_fn, self.termination_fn, self.action_mid + self.action_scale * actions, start,
            particles=self.particles, particle_reduction=self.particle_reduction,
            exploration_weight=self.exploration_weight, exploration_dims=self.exploration_dims,
            propagation=self.propagation,
        )

    def _check_observation(self, obs: torch.Tensor) -> None:
        """A ``ValueError`` naming every non-finite entry of ``obs`` ``[*B, n]``: its batch index and its
        variable (the model's ``state_names`` where it has them, else the entry's index)."""
        if obs.device.type == "meta" or bool(torch.isfinite(obs).all()):
            return
        names = getattr(self.predictor, "state_names", None)
        names = list(names) if names is not None and len(names) == obs.shape[-1] else None
        bad = ~torch.isfinite(obs.reshape(-1, obs.shape[-1]))
        rows = bad.any(-1).nonzero().flatten().tolist()
        batch = obs.shape[:-1]
        parts = []
        for row in rows[:5]:
            index, rest = [], row
            for size in reversed(batch):
                rest, i = divmod(rest, size)
                index.insert(0, i)
            entries = ", ".join(f"{names[e] if names else f'entry {e}'}={obs.reshape(-1, obs.shape[-1])[row, e].item()}"
                                for e in bad[row].nonzero().flatten().tolist())
            parts.append(f"{list(index)}: {entries}" if batch else entries)
        more = f"; and {len(rows) - 5} more" if len(rows) > 5 else ""
        raise ValueError(
            f"observation contains {int(bad.sum())} NaN or inf value(s): {'; '.join(parts)}{more}. The planner "
            f"plans from finite observations only: cut the episode, or repair the observation, before planning"
        )

    def extra_repr(self) -> str:
        return (
            f"horizon={self.horizon}, population={self.population}, iterations={self.iterations}, "
            f"particles={self.particles}, particle_reduction={self.particle_reduction!r}, "
            f"exploration_weight={self.exploration_weight}, "
            f"action_dim={self.action_dim}, plan_key={self.plan_key!r}"
        )

