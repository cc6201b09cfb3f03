"""Pieces every Gaussian world model here shares: normalisation, the log-variance bound, the NLL,
a validated setting, and the warning of an unfitted model. The checks at the public boundaries, and the policy on
non-finite values and dtypes, are :mod:`torchrl_cady.checks`'s.
"""
from __future__ import annotations

import warnings

import torch
from torch import nn
from torch.nn import functional as F

from ..checks import as_dtype, check_finite, check_number  # noqa: F401  (re-exported: their old home)

__all__ = ["Normalizer", "soft_clamp_logvar", "gaussian_nll", "check_finite", "check_number", "as_dtype",
           "UnfittedModelWarning", "ACTIVATIONS", "Choice", "renamed_keyword"]

ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh, "leaky_relu": nn.LeakyReLU, "elu": nn.ELU}


def renamed_keyword(kwargs: dict, old: str, new: str, value, default, where: str):
    """``value`` of keyword ``new``, or the value given under its old name ``old`` (popped from
    ``kwargs``, with a DeprecationWarning naming the new one).

    Args:
        kwargs: the caller's extra keywords.
        old, new: the keyword's old and new names.
        value, default: the value given under ``new`` and its default.
        where: the callable, as the messages name it.

    Returns:
        the value to use.

    Raises:
        TypeError: both names given.

    Example:
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     renamed_keyword({"ensemble_size": 3}, "ensemble_size", "members", 5, 5, "PETSWorldModel")
        3
        >>> str(caught[0].message)
        'PETSWorldModel(ensemble_size=...) is renamed PETSWorldModel(members=...)'
    """
    if old not in kwargs:
        return value
    if value != default:
        raise TypeError(f"{where} got {old}= and {new}=, two names of one setting: pass {new}= only")
    warnings.warn(f"{where}({old}=...) is renamed {where}({new}=...)", DeprecationWarning, stacklevel=3)
    return kwargs.pop(old)


class Choice:
    """A setting that must be one of ``options``: a model attribute checked on every assignment.

    Example:
        >>> class Model:
        ...     mode = Choice(("a", "b"), "How it runs.")
        >>> m = Model()
        >>> m.mode = "b"
        >>> m.mode
        'b'
        >>> m.mode = "c"
        Traceback (most recent call last):
        ...
        ValueError: mode must be one of ('a', 'b'), got 'c'
    """

    def __init__(self, options, doc: str) -> None:
        self.options, self.__doc__ = tuple(options), doc

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, objtype=None):
        return self if obj is None else obj.__dict__[self.name]

    def __set__(self, obj, value) -> None:
        if value not in self.options:
            raise ValueError(f"{self.name} must be one of {self.options}, got {value!r}")
        obj.__dict__[self.name] = value


class UnfittedModelWarning(UserWarning):
    """A world model predicts, plans or is attributed with normalisers that were never fitted."""


class Normalizer(nn.Module):
    """Per-feature affine normalisation ``(x - mean) / std``; a (near-)constant feature keeps std 1.

    A feature whose std in the data is below ``std_floor`` (Pusher's object often never moves in
    early trials) is centred but not scaled: dividing by a tiny std would turn the first real
    movement into a huge input, and a zero std into NaN. Statistics live in buffers, so they are
    saved with the model and follow it across devices.

    Example:
        >>> norm = Normalizer(2)
        >>> norm.fit(torch.tensor([[0.0, 5.0], [2.0, 5.0]]))
        >>> norm.normalize(torch.tensor([[1.0, 5.0]]))
        tensor([[0., 0.]])
    """

    def __init__(self, size: int, *, std_floor: float = 1e-5) -> None:
        super().__init__()
        self.std_floor = float(check_number("std_floor", std_floor, low=0.0))
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))
        #: Whether the statistics came from data (:meth:`fit`, or a state dict holding fitted ones).
        self.fitted = False

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        data = data.reshape(-1, self.mean.numel()).to(self.mean)
        check_finite("normalizer data", data)
        if data.shape[0] == 0:
            raise ValueError("cannot fit a normalizer on zero samples")
        self.mean.copy_(data.mean(0))
        std = data.std(0, unbiased=False) if data.shape[0] > 1 else torch.ones_like(self.std)
        self.std.copy_(torch.where(std < self.std_floor, torch.ones_like(std), std))
        self.fitted = True

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        # Once per load, not per call: loaded statistics other than the identity were fitted.
        self.fitted = bool((self.mean != 0).any() or (self.std != 1).any())

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


def soft_clamp_logvar(raw: torch.Tensor, min_logvar: torch.Tensor, max_logvar: torch.Tensor) -> torch.Tensor:
    """PETS's smooth bound of a log-variance between ``min_logvar`` and ``max_logvar``.

    ``max - softplus(max - raw)`` then ``min + softplus(. - min)``: differentiable everywhere,
    never below ``min`` and above ``max`` by at most ``log(1 + exp(min - max))`` (2.8e-5 for
    PETS's [-10, 0.5]), so the predicted variance can neither collapse nor explode.

    Args:
        raw: the raw log-variance ``[..., n]``.
        min_logvar, max_logvar: the bounds ``[n]``.

    Returns:
        the bounded log-variance, of ``raw``'s shape.

    Example:
        >>> bound = soft_clamp_logvar(torch.tensor([-50.0, 0.0, 50.0]), torch.tensor(-10.0), torch.tensor(0.5))
        >>> bound.round(decimals=3)
        tensor([-10.0000,  -0.4740,   0.5000])
    """
    logvar = max_logvar - F.softplus(max_logvar - raw)
    return min_logvar + F.softplus(logvar - min_logvar)


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample Gaussian negative log-likelihood (constants dropped), averaged over features.

    ``(mean - target)^2 * exp(-logvar) + logvar``, the form PETS uses (twice the usual NLL).

    Args:
        mean, logvar, target: ``[..., n]`` each.

    Returns:
        the NLL ``[...]``.

    Example:
        >>> gaussian_nll(torch.zeros(1, 2), torch.zeros(1, 2), torch.ones(1, 2))
        tensor([1.])
    """
    return ((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean(-1)
