"""Shadow inputs (Boruta's shadow features): copies of the inputs known to be irrelevant, a null for
``estimate_causal_structure(..., estimator="shadow")``."""
from __future__ import annotations

import torch

from ..checks import check_number, transition_fields

__all__ = ["shadow_copies", "shadow_names", "with_shadow_inputs"]


def shadow_names(state_names, action_names, copies: int = 3) -> tuple[str, ...]:
    """Names of the shadow inputs :func:`with_shadow_inputs` appends: ``shadow<c>:<name>`` for copy
    ``c`` of every state and action variable, in input order.

    Args:
        state_names, action_names: the real variables.
        copies: shadow copies of each.

    Returns:
        the names, ``copies * (n + p)`` of them.

    Example:
        >>> shadow_names(["x"], ["u"], copies=2)
        ('shadow0:x', 'shadow0:u', 'shadow1:x', 'shadow1:u')
    """
    check_number("copies", copies, low=1, integer=True)
    return tuple(f"shadow{c}:{name}" for c in range(copies) for name in (*state_names, *action_names))


def _shadows(obs: torch.Tensor, action: torch.Tensor, copies: int, generator, observation_index=None) -> torch.Tensor:
    """``copies`` blocks of every state and action column (the states: ``obs[..., observation_index]``,
    default all of ``obs``), each block the rows of one permutation: ``[N, copies * (n + p)]``."""
    if observation_index is not None:
        obs = obs[..., torch.as_tensor(observation_index, device=obs.device).long()]
    x = torch.cat([obs, action], -1)
    return torch.cat([x[torch.randperm(x.shape[0], generator=generator).to(x.device)] for _ in range(copies)], -1)


def with_shadow_inputs(data, *, copies: int = 3, generator: torch.Generator | None = None,
                       observation_index=None):
    """The transitions with shadow inputs appended to ``action``, for a contribution model that
    ``estimate_causal_structure(..., estimator="shadow")`` reads (Boruta's shadow features).

    A shadow copy is the state and action row of another transition: each copy permutes the
    transitions once, so its columns have the inputs' joint distribution (their correlations
    included) but no relation to the real inputs or the targets. Whatever a fitted model
    attributes to a shadow is the fit's own spurious dependence on an input that cannot matter,
    per output and in this data's units, collinear inputs' cancelling weights included (a
    column permuted on its own has no partner to cancel with). Build ``f^C`` over
    ``action_names=(*actions, *shadow_names(states, actions, copies))`` and fit it on the
    returned transitions; the observations, the next observations and every other entry are the
    given ones.

    Args:
        data: transitions, a TensorDict or torchrl replay buffer with ``observation``, ``action``
            and ``("next", "observation")``.

    Keyword Args:
        copies: shadow copies of each variable (the estimator's threshold was chosen with 3).
        generator: RNG of the permutations.
        observation_index: the observation entries that are state variables (a
            :class:`~torchrl_cady.world_models.PartialStateModel`'s ``modelled_index``); default
            every entry. Only those, and the actions, get shadows.

    Returns:
        A flat ``[N]`` TensorDict: ``observation``, ``action`` ``[N, p + copies * (n + p)]`` and
        ``("next", "observation")``.

    Example:
        >>> from tensordict import TensorDict
        >>> obs, act = torch.arange(8.0).reshape(4, 2), torch.ones(4, 1)
        >>> data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs}, [4])
        >>> shadowed = with_shadow_inputs(data, copies=2, generator=torch.Generator().manual_seed(0))
        >>> shadowed["action"].shape  # u, then two shadows of each of x, v, u
        torch.Size([4, 7])
        >>> sorted(shadowed["action"][:, 1].tolist()) == obs[:, 0].tolist()  # x's values, reordered
        True
        >>> rows = torch.cat([obs, act], -1).tolist()  # and each shadow row is one transition's (x, v, u)
        >>> all(row in rows for row in shadowed["action"][:, 1:4].tolist())
        True
    """
    from tensordict import TensorDict

    check_number("copies", copies, low=1, integer=True)
    obs, action, next_obs = transition_fields(data, ("observation", "action", ("next", "observation")))
    if not (obs.shape[0] == action.shape[0] == next_obs.shape[0]):
        raise ValueError(f"observation, action and next observation disagree on the number of transitions: "
                         f"{obs.shape[0]}, {action.shape[0]}, {next_obs.shape[0]}")
    action = action.to(obs.dtype)
    shadowed = torch.cat([action, _shadows(obs, action, copies, generator, observation_index)], -1)
    return TensorDict({"observation": obs, "action": shadowed, ("next", "observation"): next_obs}, [obs.shape[0]])


def _shadow_split(structure) -> tuple[tuple[str, ...], int]:
    """``(real action names, copies)`` of an f^C built over :func:`with_shadow_inputs` transitions."""
    states, actions = tuple(structure.state_names), tuple(structure.action_names)
    for p in range(len(actions)):
        copies, rest = divmod(len(actions) - p, len(states) + p)
        if copies >= 1 and rest == 0 and actions[p:] == shadow_names(states, actions[:p], copies):
            return actions[:p], copies
    raise ValueError(
        "estimator='shadow' needs a contribution model fitted with shadow inputs: build it with "
        "action_names=(*actions, *shadow_names(states, actions, copies)) and fit it on "
        f"with_shadow_inputs(data); this one's action names are {list(actions)}")


def shadow_copies(structure) -> int:
    """How many shadow copies of each variable a structure's inputs hold (its trailing action
    names, :func:`shadow_names`).

    Args:
        structure: a :class:`~torchrl_cady.causal.CausalStructure`.

    Returns:
        the number of copies.

    Raises:
        ValueError: a structure without shadows, saying how to build one.

    Example:
        >>> from torchrl_cady.causal import CausalStructure
        >>> shadow_copies(CausalStructure.full(state_names=["x"], action_names=["u", *shadow_names(["x"], ["u"], 2)]))
        2
    """
    return _shadow_split(structure)[1]
