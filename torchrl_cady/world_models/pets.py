"""PETS: a probabilistic ensemble of Gaussian MLPs (Chua et al., 2018), the main baseline."""
from __future__ import annotations

import math
import warnings
from typing import Sequence

import torch
from torch import nn

from ..checks import check_sizes
from .base import GaussianWorldModel
from .common import ACTIVATIONS, Choice, check_number, gaussian_nll, renamed_keyword, soft_clamp_logvar

__all__ = ["PETSWorldModel", "PETS_PRESETS"]

#: Architectures of the baselines. Dimensions come from the env, not from here.
PETS_PRESETS: dict[str, dict] = {
    # mbrl-lib's PETS tutorial, the paper's PETS: 416,048 parameters on cartpole (4 states, 1 action),
    # 5 x (1,200 + 2 x 40,200 + 1,608) + 8 bounds; 470,240 on Pusher (20 states, 7 actions).
    "cartpole": {"members": 5, "hidden_sizes": (200, 200, 200)},
    # PETS (S), the paper's small PETS: 2 x (24 + 2 x 20 + 40) + 8 bounds = 216 parameters on
    # cartpole, about CADY's 230 there.
    "pets_s": {"members": 2, "hidden_sizes": (4, 4, 4)},
    # mbrl-lib's default PETS config: 7 x (1,200 + 3 x 40,200 + 1,608) + 8 bounds = 863,864
    # parameters on cartpole.
    "mbrl_lib": {"members": 7, "hidden_sizes": (200, 200, 200, 200)},
}


def _as_dim(value: int | Sequence[str], what: str) -> int:
    dim = value if isinstance(value, int) else len(tuple(value))
    if dim < 1:
        raise ValueError(f"{what} must be >= 1, got {dim}")
    return int(dim)


class PETSWorldModel(GaussianWorldModel):
    """An ensemble of ``E`` Gaussian MLPs over the normalised state delta, run as one network.

    The members' weights are stacked along a leading member dimension, so every layer is one
    batched matrix product over the members (no Python loop over members). Each member outputs
    the mean and the raw log-variance of the normalised delta of every state variable; the
    log-variance is soft-clamped (``soft_clamp_logvar``) between ``min_logvar`` and
    ``max_logvar``, which, as in mbrl-lib, are **learnable parameters shared by the members**,
    ``2 x n`` of them, counted by :meth:`num_parameters` (CADY's 230 counts none: its bounds are
    buffers). :meth:`bound_penalty` adds ``0.01 * (sum max - sum min)`` so they tighten.

    Training (:meth:`loss`) runs every member on the batch (or on its own bootstrap, with
    ``per_member=True``); prediction (:meth:`normalized_forward`, hence :meth:`predict` and the
    TensorDict call) runs **one member per batch element**, chosen by ``member_propagation``
    (:attr:`member_propagations`):

    - ``"ts1"``: at every call a fresh random permutation of the flattened batch deals the
      elements out to the members in equal shares (the first ``B mod E`` members get one more), as
      mbrl-lib's ``random_model`` does: each element's member is uniform at random and independent
      of the previous calls. With fewer elements than members, a random subset of distinct members
      is used.
    - ``"tsinf"``: the element at flat index ``i`` of the batch (row-major over the batch
      dimensions) always uses member ``i % E``. With a constant batch shape during a rollout every
      particle therefore keeps its member; for a planner's ``[population, particles]`` batch with
      ``particles`` a multiple of ``E``, particle ``k`` of every candidate uses member ``k % E``.

    Only the chosen member is computed for each element: elements are grouped by member and each
    group goes through its own member's weights in the same batched product, so a prediction
    costs one member's forward per element, not ``E``.

    Keys, :meth:`predict` and the TensorDict boundary are :class:`GaussianWorldModel`'s, as for
    :class:`CADYWorldModel`; the ``mask`` argument of :meth:`normalized_forward`,
    :meth:`predict` and :meth:`loss` is accepted for that common interface and ignored.

    Args:
        state_dim: ``n``, or the state variable names (only their number is used).
        action_dim: ``p``, or the action variable names.

    Keyword Args:
        members: ``E``, the number of members (formerly ``ensemble_size``, which still works for a
            release, with a DeprecationWarning).
        hidden_sizes: hidden widths of every member (the paper's PETS: three layers of 200).
        activation: ``"silu"`` (mbrl-lib's PETS config) by default; also ``relu``, ``tanh``,
            ``leaky_relu`` (mbrl-lib's tutorial), ``elu``.
        member_propagation: ``"ts1"`` or ``"tsinf"``, see above; settable later (formerly
            ``propagation``, which still works for a release, with a DeprecationWarning).
        min_logvar, max_logvar: initial values of the learnable bounds of the normalised
            log-variance (mbrl-lib: -10 and 0.5).
        bound_penalty_weight: the weight of :meth:`bound_penalty` (mbrl-lib: 0.01).
        **kwargs: keys and the normaliser's ``std_floor``, see :class:`GaussianWorldModel`.

    Example:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> model = PETSWorldModel.from_preset("cartpole", 4, 1)
        >>> model.num_parameters()
        416048
        >>> next_obs, loc, scale = model.predict(torch.zeros(10, 4), torch.zeros(10, 1))
        >>> next_obs.shape, bool((scale > 0).all())
        (torch.Size([10, 4]), True)
        >>> mean, logvar = model.member_forward(torch.zeros(10, 5))  # every member: [E, ..., n]
        >>> mean.shape
        torch.Size([5, 10, 4])
    """

    #: The :data:`~torchrl_cady.world_models.MEMBER_PROPAGATIONS` this model implements.
    member_propagations = ("ts1", "tsinf")
    member_propagation = Choice(member_propagations, "How prediction picks a member per batch element.")
    _renamed_settings = {"ensemble_size": "members"}  # a state dict saved before the rename loads

    def __init__(
        self,
        state_dim: int | Sequence[str],
        action_dim: int | Sequence[str],
        *,
        members: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200),
        activation: str = "silu",
        member_propagation: str = "ts1",
        min_logvar: float = -10.0,
        max_logvar: float = 0.5,
        bound_penalty_weight: float = 0.01,
        **kwargs,
    ) -> None:
        members = renamed_keyword(kwargs, "ensemble_size", "members", members, 5, "PETSWorldModel")
        member_propagation = renamed_keyword(kwargs, "propagation", "member_propagation", member_propagation, "ts1",
                                             "PETSWorldModel")
        super().__init__(_as_dim(state_dim, "state_dim"), _as_dim(action_dim, "action_dim"), **kwargs)
        members = check_number("members", members, low=1, integer=True)
        hidden_sizes = check_sizes("hidden_sizes", hidden_sizes)
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose from {sorted(ACTIVATIONS)}")
        min_logvar, max_logvar = float(check_number("min_logvar", min_logvar)), float(check_number("max_logvar", max_logvar))
        if not min_logvar < max_logvar:
            raise ValueError(f"min_logvar ({min_logvar}) must be below max_logvar ({max_logvar})")
        check_number("bound_penalty_weight", bound_penalty_weight, low=0.0)
        self.members = members  # an int: check_number(integer=True) returns one
        self.hidden_sizes = hidden_sizes
        self.activation_name = activation
        self.member_propagation = member_propagation
        self.bound_penalty_weight = float(bound_penalty_weight)
        n, e = self.state_dim, self.members
        sizes = [n + self.action_dim, *self.hidden_sizes, 2 * n]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # mbrl-lib's initialisation: normal truncated at 2 std, std 1 / (2 sqrt(fan_in)), zero bias.
            std = 1.0 / (2.0 * math.sqrt(fan_in))
            weight = nn.init.trunc_normal_(torch.empty(e, fan_in, fan_out), std=std, a=-2 * std, b=2 * std)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(torch.zeros(e, 1, fan_out)))
        self.act = ACTIVATIONS[activation]()
        self.min_logvar = nn.Parameter(torch.full((n,), float(min_logvar)))
        self.max_logvar = nn.Parameter(torch.full((n,), float(max_logvar)))

    @classmethod
    def from_preset(cls, preset: str, state_dim, action_dim, **overrides) -> "PETSWorldModel":
        """A model with one of the :data:`PETS_PRESETS` architectures; keyword overrides win.

        Args:
            preset: ``"cartpole"`` (the paper's PETS, 5 members x 3 hidden layers of 200: 416,048
                parameters on cartpole), ``"pets_s"`` (PETS (S), 2 members x 3 hidden layers of 4:
                216 parameters on cartpole, about CADY's 230) or ``"mbrl_lib"`` (mbrl-lib's default
                config, 7 members x 4 hidden layers of 200: 863,864 parameters on cartpole).
            state_dim, action_dim: as for the constructor.
            **overrides: any constructor keyword.

        Example:
            >>> PETSWorldModel.from_preset("pets_s", 4, 1).num_parameters()
            216
        """
        if preset not in PETS_PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PETS_PRESETS)}")
        settings = {**PETS_PRESETS[preset], **overrides}
        if "ensemble_size" in overrides and "members" not in overrides:  # the old name overrides the preset too
            del settings["members"]
        return cls(state_dim, action_dim, **settings)

    def settings(self) -> dict:
        """Saved with the weights and compared on load (the bounds are learned: they load as weights)."""
        return {"activation": self.activation_name, "members": self.members, "hidden_sizes": list(self.hidden_sizes)}

    @property
    def ensemble_size(self) -> int:
        """Deprecated name of ``members``."""
        warnings.warn("PETSWorldModel.ensemble_size is renamed PETSWorldModel.members", DeprecationWarning, stacklevel=2)
        return self.members

    @property
    def propagation(self) -> str:
        """Deprecated name of :attr:`member_propagation`."""
        warnings.warn("PETSWorldModel.propagation is renamed PETSWorldModel.member_propagation", DeprecationWarning,
                      stacklevel=2)
        return self.member_propagation

    @propagation.setter
    def propagation(self, value: str) -> None:
        warnings.warn("PETSWorldModel.propagation is renamed PETSWorldModel.member_propagation", DeprecationWarning,
                      stacklevel=2)
        self.member_propagation = value

    def bound_penalty(self) -> torch.Tensor:
        """``bound_penalty_weight * (sum max_logvar - sum min_logvar)``, mbrl-lib's term."""
        return self.bound_penalty_weight * (self.max_logvar.sum() - self.min_logvar.sum())

    # --- the network ----------------------------------------------------------------------------
    def _mlp(self, h: torch.Tensor, members: torch.Tensor | slice | None = None) -> torch.Tensor:
        """``h`` ``[G or 1, B, d]`` through the members ``members`` (all by default): raw ``[G, B, 2n]``."""
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if members is not None:
                w, b = w[members], b[members]
            if h.shape[0] == w.shape[0]:
                h = torch.baddbmm(b, h, w)
            else:  # one input batch shared by every member
                h = torch.matmul(h, w) + b
            if k < last:
                h = self.act(h)
        return h

    def _gaussian(self, raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw_logvar = raw.split(self.state_dim, dim=-1)
        return mean, soft_clamp_logvar(raw_logvar, self.min_logvar, self.max_logvar)

    def member_forward(self, x: torch.Tensor, *, per_member: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance ``[E, ..., n]`` of the normalised delta from every member.

        Args:
            x: normalised inputs ``[..., n + p]``, given to every member, or, with
                ``per_member=True``, ``[E, ..., n + p]``: member ``e`` reads ``x[e]`` (bootstraps).

        Keyword Args:
            per_member: whether the leading dimension of ``x`` indexes the members.

        Example:
            >>> model = PETSWorldModel(2, 1, members=3, hidden_sizes=(8,))
            >>> mean, logvar = model.member_forward(torch.zeros(3, 7, 3), per_member=True)
            >>> mean.shape, logvar.shape
            (torch.Size([3, 7, 2]), torch.Size([3, 7, 2]))
        """
        d, e = self.state_dim + self.action_dim, self.members
        if x.shape[-1] != d:
            raise ValueError(f"inputs must end in dimension {d}, got shape {list(x.shape)}")
        if per_member:
            if x.dim() < 2 or x.shape[0] != e:
                raise ValueError(f"per-member inputs must start with the {e} members, got shape {list(x.shape)}")
            batch = x.shape[1:-1]
            h = x.reshape(e, -1, d)
        else:
            batch = x.shape[:-1]
            h = x.reshape(1, -1, d)
        mean, logvar = self._gaussian(self._mlp(h))
        return mean.reshape(e, *batch, -1), logvar.reshape(e, *batch, -1)

    def normalized_forward(
        self, x: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance ``[..., n]`` from one member per element of ``x`` ``[..., n + p]``.

        The member follows :attr:`member_propagation` (see the class docstring); ``mask`` is ignored.
        """
        d, e = self.state_dim + self.action_dim, self.members
        if x.shape[-1] != d:
            raise ValueError(f"inputs must end in dimension {d}, got shape {list(x.shape)}")
        batch, flat = x.shape[:-1], x.reshape(-1, d)
        size = flat.shape[0]
        if size == 0:
            empty = x.new_empty(*batch, self.state_dim)
            return empty, empty.clone()
        groups = min(e, size)
        rows = -(-size // groups)
        order, members = None, None
        if self.member_propagation == "ts1":
            order = torch.randperm(size, device=x.device)
            flat = flat[order]
            if groups < e:
                members = torch.randperm(e, device=x.device)[:groups]
        elif groups < e:
            members = slice(0, groups)
        pad = groups * rows - size
        if pad:
            flat = torch.cat([flat, flat.new_zeros(pad, d)])
        # Slot k (k = r * groups + g) goes to group g: element i of TSinf meets member i % E.
        h = flat.reshape(rows, groups, d).transpose(0, 1)
        out = self._mlp(h, members).transpose(0, 1).reshape(groups * rows, -1)[:size]
        if order is not None:
            inverse = torch.empty_like(order)
            inverse[order] = torch.arange(size, device=x.device)
            out = out[inverse]
        mean, logvar = self._gaussian(out)
        return mean.reshape(*batch, -1), logvar.reshape(*batch, -1)

    # --- training -------------------------------------------------------------------------------
    def loss(self, obs, action, next_obs, mask=None, *, per_member: bool = False) -> torch.Tensor:
        """Sum over the members of each member's mean Gaussian NLL, plus :meth:`bound_penalty`.

        mbrl-lib's ensemble loss: summing over members gives every member the gradient it would
        get if trained alone. ``mask`` is ignored.

        Args:
            obs, action, next_obs: transitions ``[..., n]``, ``[..., p]``, ``[..., n]`` that every
                member trains on, or with ``per_member=True`` ``[E, ..., dim]``, one batch per
                member (index the data with :meth:`bootstrap_indices` for PETS's bootstraps).
            mask: ignored.

        Keyword Args:
            per_member: whether the leading dimension of the data indexes the members.

        Example:
            >>> model = PETSWorldModel(2, 1, members=3, hidden_sizes=(8,))
            >>> obs, act = torch.randn(32, 2), torch.randn(32, 1)
            >>> idx = model.bootstrap_indices(32)
            >>> loss = model.loss(obs[idx], act[idx], obs[idx] + act[idx], per_member=True)
            >>> loss.shape
            torch.Size([])
        """
        mean, logvar = self.member_forward(self.inputs(obs, action), per_member=per_member)
        target = self.output_normalizer.normalize(next_obs - obs)
        nll = gaussian_nll(mean, logvar, target)
        return nll.reshape(self.members, -1).mean(1).sum() + self.bound_penalty()

    def bootstrap_indices(self, num_samples: int, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[E, num_samples]`` indices drawn with replacement: one bootstrap of the data per member.

        Args:
            num_samples: the number of transitions to draw from (and per member).

        Keyword Args:
            generator: the RNG of the draw.

        Example:
            >>> PETSWorldModel(2, 1, members=4).bootstrap_indices(10).shape
            torch.Size([4, 10])
        """
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        return torch.randint(num_samples, (self.members, num_samples), generator=generator,
                             device=self.min_logvar.device)
