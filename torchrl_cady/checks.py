"""The checks at the library's public boundaries, below every subpackage (each imports it).

Non-finite values and dtypes, said once
---------------------------------------
The public entry points check the data they are given; the hot loops never do.

- **Rejected**, with a ``ValueError`` that names the tensor (``check_finite``): NaN or inf in
  the observation and the warm-start plan given to a planner (``plan``, ``score``, the TensorDict
  call), in fit data (:func:`~torchrl_cady.world_models.as_transitions`, hence
  ``fit_world_model``, ``fit_cady`` and ``GaussianNLLLoss``), in the inputs of
  ``estimate_causal_structure`` (every row, before a subsample is drawn) and in the inputs of a
  user's call of ``predict`` (and of a world model's TensorDict call).
- **Hyperparameters** (planner, fitting, estimation, model settings) reject NaN, and inf where
  a finite value is meant, when they are given (``check_number``).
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
statistics, which is almost always a mistake: it warns once
(:class:`~torchrl_cady.world_models.UnfittedModelWarning`).
Benchmarks that time untrained models on purpose silence it with
``warnings.filterwarnings("ignore", category=UnfittedModelWarning)``.
"""
from __future__ import annotations

import math
import numbers

import torch

__all__ = ["check_finite", "check_number", "as_dtype", "transition_fields"]


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raise a ``ValueError`` naming ``name`` when ``tensor`` holds NaN or inf (the module's policy).

    Args:
        name: how the message names the tensor.
        tensor: any tensor (on the meta device, nothing is checked).

    Raises:
        ValueError: NaN or inf in ``tensor``: their count and the first one's flat index.

    Example:
        >>> check_finite("observation", torch.tensor([0.0, float("nan")]))
        Traceback (most recent call last):
        ...
        ValueError: observation contains 1 NaN or inf value(s) (first at flat index 1)
    """
    if tensor.device.type == "meta":  # shapes only, no values to check (tests/test_device.py plans there)
        return
    finite = torch.isfinite(tensor)
    if not finite.all():
        bad = ~finite.reshape(-1)
        raise ValueError(f"{name} contains {int(bad.sum())} NaN or inf value(s) (first at flat index {int(bad.nonzero()[0])})")


def as_dtype(name: str, tensor, dtype: torch.dtype) -> torch.Tensor:
    """``tensor`` as a tensor of ``dtype``: floating and integer inputs are cast; others refused.

    Args:
        name: how a message names the tensor.
        tensor: the value given.
        dtype: the model's dtype.

    Returns:
        the tensor, cast where needed.

    Raises:
        TypeError: not a tensor, or a bool or complex one.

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

    Args:
        name: how the message names the setting.
        value: the value given.

    Keyword Args:
        low, high: the bounds (None: unbounded); ``low_open`` / ``high_open`` exclude them.
        integer: an integer is wanted (``2.0`` is taken as 2).
        finite: inf is refused.

    Returns:
        ``value`` (an ``int`` with ``integer=True``).

    Raises:
        ValueError: not such a number, naming the setting, the rule and the value.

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


def check_sizes(name: str, sizes) -> tuple[int, ...]:
    """``sizes`` as a tuple of positive integers (hidden-layer widths; empty: no hidden layer), else
    a ``ValueError`` naming ``name``: a fraction such as ``2.5`` is refused rather than truncated.

    Example:
        >>> check_sizes("hidden_sizes", [32, 32.0])
        (32, 32)
        >>> check_sizes("hidden_sizes", [2.5])
        Traceback (most recent call last):
        ...
        ValueError: hidden_sizes[0] must be an integer in [1, inf], got 2.5
    """
    if isinstance(sizes, (str, bytes)) or not hasattr(sizes, "__iter__"):
        raise ValueError(f"{name} must be a sequence of positive integers, got {sizes!r}")
    return tuple(check_number(f"{name}[{i}]", h, low=1, integer=True) for i, h in enumerate(sizes))


def transition_fields(data, keys) -> list[torch.Tensor]:
    """The entries ``keys`` of a TensorDict or a torchrl replay buffer of transitions, each flat
    ``[N, dim]``: how fitting and estimation read the same data (values are not checked here).

    Args:
        data: a TensorDict or a torchrl ``ReplayBuffer``.
        keys: the entries to read.

    Returns:
        one ``[N, dim]`` tensor per key.

    Raises:
        ValueError: an empty buffer.
        TypeError: neither a TensorDict nor a buffer.
        KeyError: a missing key, listing those present.

    Example:
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"observation": torch.zeros(2, 3, 4)}, [2, 3])
        >>> transition_fields(data, ["observation"])[0].shape
        torch.Size([6, 4])
    """
    from tensordict import TensorDictBase
    from torchrl.data import ReplayBuffer

    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("the replay buffer is empty")
        data = data[:]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"expected a TensorDict or a torchrl ReplayBuffer, got {type(data).__name__}")
    missing = [k for k in keys if k not in data.keys(include_nested=True)]
    if missing:
        raise KeyError(f"transitions need keys {missing}; the data has {list(data.keys(True, True))}")
    return [data.get(k).reshape(-1, data.get(k).shape[-1]) for k in keys]
