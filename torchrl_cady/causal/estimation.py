"""Estimating the causal structure distribution from Integrated Gradients of a contribution model."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from ..world_models.common import as_dtype, check_finite, check_number
from .structure import CausalStructure

__all__ = ["integrated_gradients", "quadrature", "edge_probabilities", "estimate_causal_structure"]

QUADRATURE_METHODS = ("gausslegendre", "riemann_trapezoid", "riemann_middle", "riemann_left", "riemann_right")


def quadrature(steps: int, method: str = "gausslegendre") -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes ``alpha`` in [0, 1] and weights (summing to 1) of a rule for ``integral_0^1 g``.

    The names are captum's, so results can be compared rule for rule.
    """
    check_number("steps", steps, low=1, integer=True)
    if steps < 1 or (method == "riemann_trapezoid" and steps < 2):
        raise ValueError(f"{method} needs more integration steps, got {steps}")
    if method == "gausslegendre":
        nodes, weights = np.polynomial.legendre.leggauss(steps)
        alphas, weights = (nodes + 1.0) / 2.0, weights / 2.0
    elif method == "riemann_trapezoid":
        alphas = np.linspace(0.0, 1.0, steps)
        weights = np.full(steps, 1.0 / (steps - 1))
        weights[[0, -1]] /= 2.0
    elif method in ("riemann_middle", "riemann_left", "riemann_right"):
        offset = {"riemann_middle": 0.5, "riemann_left": 0.0, "riemann_right": 1.0}[method]
        alphas = (np.arange(steps) + offset) / steps
        weights = np.full(steps, 1.0 / steps)
    else:
        raise ValueError(f"unknown quadrature {method!r}; choose from {QUADRATURE_METHODS}")
    return torch.as_tensor(alphas, dtype=torch.float32), torch.as_tensor(weights, dtype=torch.float32)


def _input_jacobian(fn, points: torch.Tensor) -> torch.Tensor:
    """``d fn_j / d x_i`` at every row, ``[P, n, d]``: one forward and one backward vectorised over
    the ``n`` outputs (``is_grads_batched``). Rows are independent, so the gradient of output
    ``j`` summed over rows is every row's own gradient. Measured 6x faster than
    ``vmap(jacrev(fn))`` on the Pusher preset, which also held about 2 MB per point."""
    with torch.enable_grad():
        points = points.detach().requires_grad_(True)
        out = fn(points)
        n = out.shape[-1]
        basis = torch.eye(n, dtype=out.dtype, device=out.device)[:, None, :].expand(n, *out.shape)
        (grads,) = torch.autograd.grad(out, points, grad_outputs=basis, is_grads_batched=True)
    return grads.transpose(0, 1)


def integrated_gradients(
    fn: Callable[[torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    baseline: torch.Tensor | None = None,
    *,
    steps: int = 32,
    method: str = "gausslegendre",
    chunk_size: int = 4096,
) -> torch.Tensor:
    """Integrated Gradients of every output of ``fn`` w.r.t. every input, all outputs at once.

    ``IG[b, i, j] = (x_i - x'_i) * integral_0^1 d fn_j(x' + a (x - x')) / d x_i da``, indexed
    ``[sample, input, output]`` like the masks. One backward pass vectorised over the outputs
    (``is_grads_batched``) per chunk of path points replaces ``n`` separate backward passes.
    Completeness: ``IG[b].sum(0)`` approximates
    ``fn(x_b) - fn(x')``.

    Args:
        fn: maps a batch ``[B, d]`` to ``[B, n]`` and treats rows independently.
        x: inputs ``[B, d]``.
        baseline: the null input ``x'`` ``[d]`` (zeros by default).

    Keyword Args:
        steps: number of quadrature nodes on the path.
        method: quadrature rule, see :func:`quadrature`.
        chunk_size: path points per forward/backward pass (bounds memory).

    Example:
        >>> w = torch.tensor([[1.0, 0.0], [2.0, 3.0]])  # f(x) = x @ w: input 0 feeds both outputs
        >>> integrated_gradients(lambda x: x @ w, torch.ones(1, 2))[0].round(decimals=4)
        tensor([[1., 0.],
                [2., 3.]])
    """
    if x.dim() != 2:
        raise ValueError(f"x must be [batch, features], got shape {list(x.shape)}")
    check_finite("x", x)
    baseline = torch.zeros_like(x[0]) if baseline is None else baseline.to(x)
    if baseline.shape != x.shape[1:]:
        raise ValueError(f"baseline must have shape {list(x.shape[1:])}, got {list(baseline.shape)}")
    alphas, weights = (t.to(x) for t in quadrature(steps, method))
    diff = x - baseline
    points = (baseline + alphas[:, None, None] * diff).reshape(-1, x.shape[1])  # [steps * B, d]
    grads = torch.cat([_input_jacobian(fn, chunk) for chunk in points.split(chunk_size)])
    grads = grads.reshape(steps, x.shape[0], -1, x.shape[1])  # [steps, B, n, d]
    avg = torch.einsum("s,sbnd->bdn", weights, grads)
    return diff.unsqueeze(-1) * avg


def edge_probabilities(attributions: torch.Tensor, *, rho_min: float = 0.02, smoothing: str = "cbrt") -> torch.Tensor:
    """The paper's map from aggregated attributions ``[n + p, n]`` to edge probabilities.

    ``p_ij = clip(s(|A_ij|) / max_i s(|A_:j|), rho_min, 1 - rho_min)``: the maximum is over the
    candidate parents ``i`` of each output ``j`` (the paper writes ``max_j``; this per-output
    reading is the one that makes each column's strongest parent 1 - rho_min). An output with no
    attribution at all (a constant delta) has no evidence of any parent: its column is ``rho_min``.

    Args:
        attributions: non-negative aggregated attributions, ``[input, output]``.

    Keyword Args:
        rho_min: the clip bound, in (0, 0.5).
        smoothing: ``"cbrt"`` (the paper's cube root) or ``"none"``.

    Example:
        >>> edge_probabilities(torch.tensor([[8.0, 0.0], [1.0, 0.0]]))
        tensor([[0.9800, 0.0200],
                [0.5000, 0.0200]])
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    if attributions.dim() != 2:
        raise ValueError(f"attributions must be [inputs, outputs], got shape {list(attributions.shape)}")
    if not torch.isfinite(attributions).all():
        raise ValueError("attributions contain NaN or inf")
    a = attributions.abs()
    if smoothing == "cbrt":
        a = a.pow(1.0 / 3.0)
    elif smoothing != "none":
        raise ValueError(f"unknown smoothing {smoothing!r}; choose 'cbrt' or 'none'")
    top = a.amax(0, keepdim=True)
    ratio = torch.where(top > 0, a / top.clamp_min(torch.finfo(a.dtype).tiny), torch.zeros_like(a))
    return ratio.clamp(rho_min, 1.0 - rho_min)


def _observations_and_actions(data) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obs, action)`` of a TensorDict or replay buffer of transitions."""
    if isinstance(data, torch.Tensor):
        raise TypeError(
            "estimate_causal_structure(model, obs, action): pass the actions too, or a TensorDict / replay buffer"
        )
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("the replay buffer is empty")
        data = data[:]
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"expected tensors, a TensorDict or a torchrl ReplayBuffer, got {type(data).__name__}")
    missing = [k for k in ("observation", "action") if k not in data.keys(include_nested=True)]
    if missing:
        raise KeyError(f"the transitions need keys {missing}; they have {list(data.keys(True, True))}")
    obs, action = data.get("observation"), data.get("action")
    return obs.reshape(-1, obs.shape[-1]), action.reshape(-1, action.shape[-1])


def estimate_causal_structure(
    contribution_model,
    obs,
    action: torch.Tensor | None = None,
    *,
    steps: int = 32,
    method: str = "gausslegendre",
    rho_min: float = 0.02,
    smoothing: str = "cbrt",
    max_samples: int | None = 2000,
    generator: torch.Generator | None = None,
) -> CausalStructure:
    """Edge probabilities ``p^D`` from Integrated Gradients of a fitted contribution model ``f^C``.

    The second phase of the paper's procedure (the first is fitting ``f^C``, a
    :class:`~torchrl_cady.world_models.CADYWorldModel` with a ``CausalStructure.full`` structure,
    with :func:`~torchrl_cady.world_models.fit_world_model`). Attributions are of ``f^C``'s
    predicted mean (not its variance) in normalised input space with the null input 0, under an
    explicit all-ones mask: the model's ``attributed_mean``. The mean ``|IG|`` over samples
    (signed values would cancel) goes through :func:`edge_probabilities`. For an ``f^C`` with
    several members (``CADYWorldModel(..., members=K)``) the attributed function is the members'
    mean prediction: by linearity its IG is the mean of the members' signed IGs, so attributions
    that only one fit's SGD noise put on a non-edge tend to cancel, while the true edges, on which
    all agree, remain.

    Args:
        contribution_model: the fitted, fully wired ``f^C``.
        obs: the transitions' observations ``[N, n]``, or the transitions themselves: a
            TensorDict or a torchrl replay buffer with ``observation`` and ``action`` (what
            :func:`~torchrl_cady.world_models.fit_world_model` takes).
        action: the actions ``[N, p]`` when ``obs`` is a tensor.

    Keyword Args:
        steps, method: IG quadrature (defaults: 32-node Gauss-Legendre, exact for polynomials of
            degree 63 along the path).
        rho_min, smoothing: see :func:`edge_probabilities`.
        max_samples: a random subset of at most this many transitions is attributed.
        generator: RNG of that subset.

    Returns:
        A :class:`CausalStructure` with ``f^C``'s variable names.
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    if max_samples is not None:
        check_number("max_samples", max_samples, low=1, integer=True)
    if action is None:
        obs, action = _observations_and_actions(obs)
    # The input policy of torchrl_cady.world_models.common: cast, and every row checked (not only
    # the subsample attributed below, or a NaN row would pass or fail by the luck of the draw).
    dtype = getattr(contribution_model, "dtype", torch.float32)
    obs, action = as_dtype("observation", obs, dtype), as_dtype("action", action, dtype)
    if obs.shape[0] == 0 or action.shape[0] == 0:
        raise ValueError(f"no transitions to attribute: observation {list(obs.shape)}, action {list(action.shape)}")
    check_finite("observation", obs)
    check_finite("action", action)
    structure = contribution_model.structure
    if not bool((structure.probs == 1).all()):
        raise ValueError("the contribution model must be fully wired: build it with CausalStructure.full(...)")
    x = contribution_model.inputs(obs, action).detach()
    if max_samples is not None and x.shape[0] > max_samples:
        x = x[torch.randperm(x.shape[0], generator=generator)[:max_samples].to(x.device)]
    was_training = contribution_model.training
    contribution_model.eval()
    ig = integrated_gradients(contribution_model.attributed_mean, x, steps=steps, method=method)
    contribution_model.train(was_training)
    probs = edge_probabilities(ig.abs().mean(0), rho_min=rho_min, smoothing=smoothing)
    return CausalStructure(probs.detach(), state_names=structure.state_names, action_names=structure.action_names)
