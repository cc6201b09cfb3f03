"""Pieces every Gaussian world model here shares: normalisation, the log-variance bound, the NLL,
and the checks at the library's public boundaries.

Non-finite values and dtypes, said once
---------------------------------------
The public entry points check the data they are given; the hot loops never do.

- **Rejected**, with a ``ValueError`` that names the tensor (:func:`check_finite`): NaN or inf in
  the observation and the warm-start plan given to a planner (``plan``, ``score``, the TensorDict
  call), in fit data (:func:`~torchrl_cady.world_models.as_transitions`, hence
  ``fit_world_model``, ``fit_cady`` and ``GaussianNLLLoss``), in the inputs of
  ``estimate_causal_structure`` (every row, before a subsample is drawn) and in the inputs of a
  user's call of ``predict`` (and of a world model's TensorDict call).
- **Hyperparameters** (planner, fitting, estimation, model settings) reject NaN, and inf where
  a finite value is meant, when they are given (:func:`check_number`).
- **Never checked**: the steps inside ``rollout``, CADY's fused planner step, ``ModelEnv``'s
  imagined steps and the minibatches of a fit. An imagined trajectory that diverges to inf or
  NaN is not an error: its return ranks last (the planners' scoring rule). These paths call
  ``predict_unchecked``, the same step without the boundary checks, so planning gets no host
  synchronisation from this policy. Call it too under ``torch.func`` transforms and
  ``torch.compile``, where a value check is data-dependent control flow.
- **dtypes**: floating inputs of any precision (float64 from MuJoCo, float16, bfloat16) and
  integer inputs are accepted at the same boundaries and cast to the model's dtype; outputs come
  in the model's dtype.

A model whose normalisers were never fitted (nor loaded) still predicts with identity
statistics, which is almost always a mistake: it warns once (:class:`UnfittedModelWarning`).
Benchmarks that time untrained models on purpose silence it with
``warnings.filterwarnings("ignore", category=UnfittedModelWarning)``.
"""
from __future__ import annotations

import math
import numbers
import warnings

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["Normalizer", "soft_clamp_logvar", "gaussian_nll", "check_finite", "check_number", "as_dtype",
           "UnfittedModelWarning", "ACTIVATIONS"]

ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh, "leaky_relu": nn.LeakyReLU, "elu": nn.ELU}


class UnfittedModelWarning(UserWarning):
    """A world model predicts, plans or is attributed with normalisers that were never fitted."""


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raise a ``ValueError`` naming ``name`` when ``tensor`` holds NaN or inf (the module's policy).

    Example:
        >>> check_finite("observation", torch.tensor([0.0, float("nan")]))
        Traceback (most recent call last):
        ...
        ValueError: observation contains 1 NaN or inf value(s) (first at flat index 1)
    """
    finite = torch.isfinite(tensor)
    if not finite.all():
        bad = ~finite.reshape(-1)
        raise ValueError(f"{name} contains {int(bad.sum())} NaN or inf value(s) (first at flat index {int(bad.nonzero()[0])})")


def as_dtype(name: str, tensor, dtype: torch.dtype) -> torch.Tensor:
    """``tensor`` as a tensor of ``dtype``: floating and integer inputs are cast; others refused.

    Example:
        >>> as_dtype("observation", torch.zeros(2, dtype=torch.float64), torch.float32).dtype
        torch.float32
    """
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tensor.dtype == dtype:
        return tensor
    if tensor.dtype == torch.bool or tensor.is_complex():
        raise TypeError(f"{name} must hold real numbers, got dtype {tensor.dtype}")
    return tensor.to(dtype)


def check_number(name: str, value, *, low: float | None = None, high: float | None = None, low_open: bool = False,
                 high_open: bool = False, integer: bool = False, finite: bool = True):
    """``value`` if it is a real number (an integer with ``integer=True``) in the given range, else a
    ``ValueError`` naming ``name``. ``bool`` is not a number here, and NaN is never in range.

    Example:
        >>> check_number("alpha", 0.1, low=0.0, high=1.0, high_open=True)
        0.1
        >>> check_number("elite_ratio", float("nan"), low=0.0, high=1.0)
        Traceback (most recent call last):
        ...
        ValueError: elite_ratio must be a finite number in [0.0, 1.0], got nan
    """
    kind = "an integer" if integer else ("a finite number" if finite else "a number")
    span = ""
    if low is not None or high is not None:
        span = f" in {'(' if low_open else '['}{'-inf' if low is None else low}, {'inf' if high is None else high}{')' if high_open else ']'}"
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ok and integer:
        ok = isinstance(value, numbers.Integral) or (float(value).is_integer())
    if ok:
        v = float(value)
        ok = not math.isnan(v) and (math.isfinite(v) or not finite)
        ok = ok and (low is None or (v > low if low_open else v >= low)) and (high is None or (v < high if high_open else v <= high))
    if not ok:
        raise ValueError(f"{name} must be {kind}{span}, got {value!r}")
    return int(value) if integer else value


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
    """
    logvar = max_logvar - F.softplus(max_logvar - raw)
    return min_logvar + F.softplus(logvar - min_logvar)


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample Gaussian negative log-likelihood (constants dropped), averaged over features.

    ``(mean - target)^2 * exp(-logvar) + logvar``, the form PETS uses (twice the usual NLL).
    """
    return ((mean - target).pow(2) * torch.exp(-logvar) + logvar).mean(-1)
