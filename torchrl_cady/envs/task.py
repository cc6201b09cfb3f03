"""A task as data: everything the library, the recipes and the benchmarks need to know about an env.

A :class:`TaskSpec` names the env (a gymnasium id, or a factory of a torchrl env) and the
transforms it needs, the variables (which entries of the flat observation are modelled and which
are passed through unchanged, as Pusher's goal is), the batched torch reward and termination the
planners score with, and the true causal graph where it is known. It holds no hyperparameters:
those belong to recipes. Dimensions still come from the env's specs; the names here must agree
with them, which :meth:`TaskSpec.make_env` checks.

The registry (:mod:`torchrl_cady.envs.registry`) maps a name to its spec; a user's own task needs
no registration at all: build a ``TaskSpec`` and pass it wherever a task name is accepted.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import torch
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import CatTensors, Compose, DoubleToFloat, EnvBase, GymEnv, Transform, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader

from ..checks import check_number
from ..world_models.partial import PartialStateModel

__all__ = ["SteadyObjective", "TaskSpec", "UprightObjective"]

TransitionFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class SteadyObjective:
    """A planning objective for a balancing task: its survival reward times
    ``1 - sum_k weight_k min(1, (next_obs[..., index_k] / scale_k)^2)``.

    It ranks the survivors by how still they keep the chosen entries (each term saturates at its
    ``scale``), because a survival reward (1 per step alive: Cartpole, InvertedPendulum) ties
    almost every candidate once balancing is easy (docs/cartpole_ablation.md). The weights sum to less than 1, so an alive
    step is still worth at least ``1 - sum(weights) > 0`` and surviving one step longer beats any
    penalty. It is a variant of the task's objective, not the env's reward: returns and
    evaluations stay the env's.

    Args:
        reward_fn: the task's survival reward ``(obs, action, next_obs) -> [...]``.
        terms: ``(index, scale, weight)`` per penalised entry of the flat observation: ``scale > 0``
            in the entry's units, ``weight >= 0``, the weights summing to less than 1.

    Example:
        >>> from torchrl_cady.envs.cartpole import cartpole_reward
        >>> still = SteadyObjective(cartpole_reward, ((2, 0.2, 0.1), (1, 1.0, 0.5)))  # angle, cart speed
        >>> still(None, None, torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.1, 0.0], [0.0, 3.0, 0.0, 0.0]]))
        tensor([1.0000, 0.8500, 0.5000])
    """

    reward_fn: TransitionFn
    terms: tuple[tuple[int, float, float], ...]

    def __post_init__(self) -> None:
        if not callable(self.reward_fn):
            raise TypeError(f"reward_fn must be callable, got {type(self.reward_fn).__name__}")
        try:  # (a lone triple (2, 0.2, 0.1), missing its outer tuple, is refused here)
            terms = tuple(tuple(term) for term in self.terms)
        except TypeError:
            terms = ()
        if not terms or any(len(term) != 3 for term in terms):
            raise ValueError(f"terms must be one or more (index, scale, weight) triples, got {self.terms!r}")
        for index, scale, weight in terms:
            check_number("index", index, low=0, integer=True)
            check_number("scale", scale, low=0.0, low_open=True)
            check_number("weight", weight, low=0.0, high=1.0, high_open=True)
        total = sum(weight for _, _, weight in terms)
        if total >= 1.0:
            raise ValueError(f"the terms' weights must sum to less than 1 (an alive step must stay worth more than "
                             f"nothing), got {total:g}")
        object.__setattr__(self, "terms", terms)

    def __call__(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        factor = None
        for index, scale, weight in self.terms:
            ratio = next_obs[..., index] / scale
            penalty = (ratio * ratio).clamp_(max=1.0).mul_(weight)
            factor = 1.0 - penalty if factor is None else factor.sub_(penalty)
        return self.reward_fn(obs, action, next_obs) * factor


class UprightObjective(SteadyObjective):
    """The one-term :class:`SteadyObjective` on the pole's angle: the survival reward times
    ``1 - weight min(1, (angle / max_angle)^2)``, so an alive step is worth at least ``1 - weight``.

    Args:
        reward_fn: the task's survival reward ``(obs, action, next_obs) -> [...]``.
        angle_index: the pole angle's entry in the flat observation.
        max_angle: the angle at which the env terminates (radians).

    Keyword Args:
        weight: in ``[0, 1)``. Default 0.1.

    Example:
        >>> from torchrl_cady.envs.cartpole import cartpole_reward
        >>> upright = UprightObjective(cartpole_reward, angle_index=2, max_angle=0.2)
        >>> upright(None, None, torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.1, 0.0], [0.0, 0.0, 0.3, 0.0]]))
        tensor([1.0000, 0.9750, 0.0000])
    """

    def __init__(self, reward_fn: TransitionFn, angle_index: int, max_angle: float, *, weight: float = 0.1) -> None:
        check_number("max_angle", max_angle, low=0.0, low_open=True)
        super().__init__(reward_fn, ((angle_index, max_angle, weight),))


@dataclass(frozen=True)
class TaskSpec:
    """One task: its env, its variables, its objective and (when known) its causal graph.

    Args:
        name: the registry name (also used in run folders and logs).
        env_id: the gymnasium id, made with torchrl's ``GymEnv``; or give ``make_base_env``.
        state_names: the modelled state variables, in the order of the flat observation.
        action_names: the action variables.
        reward_fn: batched ``reward_fn(obs, action, next_obs) -> [...]`` on full flat
            observations, equal to the env's own reward (tested step by step); ``None`` for a task
            used only for system identification.
        termination_fn: batched ``termination_fn(obs, action, next_obs) -> bool [...]`` or None.
        env_kwargs: keyword arguments of the env's constructor.
        make_base_env: ``make_base_env(device=..., **env_kwargs) -> EnvBase`` instead of ``env_id``.
        float64: whether the env emits float64 observations (MuJoCo): a ``DoubleToFloat`` is added.
        observation_keys: the observation entries concatenated, in this order, into the flat
            ``"observation"`` the models see (a dict observation such as ``observation`` and
            ``desired_goal``); one key that is ``"observation"`` means no flattening.
        observation_names: the names of every entry of the flat observation, when some are not
            modelled; default ``state_names`` (all modelled). Entries not in ``state_names`` are
            passed through unchanged by the world model (``PartialStateModel``).
        true_graph: ``true_graph() -> bool [n + p, n]`` (``[input, output]`` over the modelled
            states) where the dynamics are known.
        weak_edges: ``(input, output)`` true edges too weak to identify from typical data.
        truth_holds: ``truth_holds(obs, action, next_obs) -> bool [...]``: the transitions on which
            ``true_graph`` holds (PointMaze: away from the walls), or None for all. An AUROC is then
            scored on a structure estimated from those transitions only.
        objectives: further planning objectives by name, each with ``reward_fn``'s signature:
            a planner may score candidates with one of them instead of the env's reward (which
            every evaluation still reports). Cartpole's and InvertedPendulum's ``"upright"``
            (an :class:`UprightObjective`); see :meth:`objective`.
        success_key: the env's ``info`` entry that says an episode succeeded (``"is_success"``,
            ``"success"``): :meth:`make_env` reads it into the TensorDict as a float ``[1]``
            (1.0 for success) beside ``reward``, and evaluation logs its value at the last step.
        preset: the paper's CADY architecture for this task (``CADY_PRESETS``), if it has one.
        transforms: factories of further torchrl transforms, applied last, in order.

    Example:
        >>> spec = TaskSpec("toy", "torchrl_cady/ContinuousCartPole-v0", ("x", "x_dot", "theta", "theta_dot"),
        ...                 ("force",))
        >>> env = spec.make_env(seed=0)
        >>> env.observation_spec["observation"].shape, spec.modelled_index is None
        (torch.Size([4]), True)
    """

    name: str
    env_id: str | None
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    reward_fn: TransitionFn | None = None
    termination_fn: TransitionFn | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    make_base_env: Callable[..., EnvBase] | None = None
    float64: bool = False
    observation_keys: tuple[NestedKey, ...] = ("observation",)
    observation_names: tuple[str, ...] | None = None
    true_graph: Callable[[], torch.Tensor] | None = None
    weak_edges: tuple[tuple[int, int], ...] = ()
    truth_holds: TransitionFn | None = None
    objectives: Mapping[str, TransitionFn] = field(default_factory=dict)
    success_key: str | None = None
    preset: str | None = None
    transforms: tuple[Callable[[], Transform], ...] = ()

    def __post_init__(self) -> None:
        for name in ("state_names", "action_names", "observation_keys", "weak_edges", "transforms"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.observation_names is not None:
            object.__setattr__(self, "observation_names", tuple(self.observation_names))
        if (self.env_id is None) == (self.make_base_env is None):
            raise ValueError(f"task {self.name!r}: give exactly one of env_id and make_base_env")
        if not self.state_names or not self.action_names:
            raise ValueError(f"task {self.name!r}: state_names and action_names must be non-empty")
        names = self.state_names + self.action_names
        if len(set(names)) != len(names):
            raise ValueError(f"task {self.name!r}: a variable name is used twice in {names}")
        missing = [s for s in self.state_names if s not in self.all_observation_names]
        if missing:
            raise ValueError(f"task {self.name!r}: state names {missing} are not in observation_names")
        for name in ("reward_fn", "termination_fn", "true_graph", "make_base_env", "truth_holds"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise TypeError(f"task {self.name!r}: {name} must be callable or None, got {type(value).__name__}")
        for key, value in self.objectives.items():
            if not callable(value):
                raise TypeError(f"task {self.name!r}: objective {key!r} must be callable, got {type(value).__name__}")
        if "reward" in self.objectives:
            raise ValueError(f"task {self.name!r}: objectives are not named 'reward' (the name of the env's own reward)")
        n, p = len(self.state_names), len(self.action_names)
        for i, j in self.weak_edges:
            if not (0 <= i < n + p and 0 <= j < n):
                raise ValueError(f"task {self.name!r}: weak edge {(i, j)} is outside the [{n + p}, {n}] graph")

    # --- variables ------------------------------------------------------------------------------
    @property
    def all_observation_names(self) -> tuple[str, ...]:
        """Names of every entry of the flat observation (modelled or passed through)."""
        return self.observation_names if self.observation_names is not None else self.state_names

    @property
    def observation_dim(self) -> int:
        return len(self.all_observation_names)

    @property
    def modelled_index(self) -> tuple[int, ...] | None:
        """Positions of the modelled states in the flat observation; ``None`` when all are modelled."""
        if self.all_observation_names == self.state_names:
            return None
        return tuple(self.all_observation_names.index(s) for s in self.state_names)

    def truth(self) -> torch.Tensor | None:
        """The true graph ``[n + p, n]`` (bool), or ``None`` where it is unknown."""
        if self.true_graph is None:
            return None
        graph = torch.as_tensor(self.true_graph()).bool()
        shape = (len(self.state_names) + len(self.action_names), len(self.state_names))
        if tuple(graph.shape) != shape:
            raise ValueError(f"task {self.name!r}: true_graph() has shape {list(graph.shape)}, expected {list(shape)}")
        return graph

    def objective(self, name: str | None = "reward") -> TransitionFn:
        """The planning objective ``name``: ``"reward"`` (or ``None``) is :attr:`reward_fn`, the env's
        own reward; any other name is one of :attr:`objectives`.

        Example:
            >>> from torchrl_cady.envs import get_task
            >>> task = get_task("cartpole")
            >>> task.objective() is task.reward_fn, sorted(task.objectives)
            (True, ['upright'])
        """
        if name in (None, "reward"):
            if self.reward_fn is None:
                raise ValueError(f"task {self.name!r} has no reward_fn (system identification only): nothing to plan for")
            return self.reward_fn
        if name not in self.objectives:
            raise ValueError(f"task {self.name!r} has no planning objective {name!r}; choose 'reward' (the env's) "
                             f"or one of {sorted(self.objectives)}")
        return self.objectives[name]

    def identifiable_edges(self) -> torch.Tensor:
        """Bool ``[n + p, n]``: every entry but the weak edges (the ones an AUROC can fairly score)."""
        keep = torch.ones(len(self.state_names) + len(self.action_names), len(self.state_names), dtype=torch.bool)
        for i, j in self.weak_edges:
            keep[i, j] = False
        return keep

    # --- env ------------------------------------------------------------------------------------
    def make_env(self, *, device: str | torch.device = "cpu", seed: int | None = None, **env_kwargs) -> EnvBase:
        """The torchrl env: the base env, float64 cast, flattening, then the extra transforms.

        Keyword arguments override :attr:`env_kwargs`. The flat observation's size is checked
        against :attr:`all_observation_names` and the action's against :attr:`action_names`.
        """
        kwargs = {**self.env_kwargs, **env_kwargs}
        if self.make_base_env is not None:
            env = self.make_base_env(device=device, **kwargs)
        else:
            env = GymEnv(self.env_id, device=device, **kwargs)
        if self.success_key is not None:
            if not hasattr(env, "set_info_dict_reader"):
                raise TypeError(f"task {self.name!r}: success_key needs a gym-like env (with set_info_dict_reader), "
                                f"got {type(env).__name__}")
            env.set_info_dict_reader(_InfoFlagReader(self.success_key))
        transforms: list[Transform] = []
        if self.float64:
            transforms.append(DoubleToFloat())  # MuJoCo observations arrive as float64
        if tuple(self.observation_keys) != ("observation",):
            # sort=False: in the order of observation_keys (CatTensors sorts keys by name by default)
            transforms.append(CatTensors(list(self.observation_keys), out_key="observation", del_keys=False, sort=False))
        transforms += [make() for make in self.transforms]
        if transforms:
            env = TransformedEnv(env, Compose(*transforms))
        obs_dim = env.observation_spec["observation"].shape[-1]
        act_dim = env.action_spec.shape[-1]
        if (obs_dim, act_dim) != (self.observation_dim, len(self.action_names)):
            raise ValueError(
                f"task {self.name!r}: the env has observation dim {obs_dim} and action dim {act_dim}, the spec names "
                f"{self.observation_dim} observation entries and {len(self.action_names)} actions"
            )
        if seed is not None:
            env.set_seed(seed)
        return env

    def wrap_model(self, model):
        """``model`` (of the modelled states) presented on the full observation: a
        :class:`~torchrl_cady.world_models.PartialStateModel` when some entries pass through."""
        if self.modelled_index is None:
            return model
        return PartialStateModel(model, self.observation_dim, list(self.modelled_index))



class _InfoFlagReader(BaseInfoDictReader):
    """One ``info`` entry as a float32 ``[1]`` (a bool becomes 1.0 / 0.0; absent, as at a Fetch
    reset, 0.0). torchrl's ``default_info_dict_reader`` fails on a plain Python bool (PointMaze's
    ``info["success"]``)."""

    def __init__(self, key: str) -> None:
        self.key = key

    def __call__(self, info_dict, tensordict):
        value = float(info_dict.get(self.key, 0.0)) if isinstance(info_dict, Mapping) else 0.0
        tensordict.set(self.key, torch.tensor([value], dtype=torch.float32, device=tensordict.device))
        return tensordict

    @property
    def info_spec(self):
        return Composite({self.key: Unbounded((1,), dtype=torch.float32)}, shape=[])
