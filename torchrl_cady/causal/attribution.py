"""Integrated Gradients of every output of a function with respect to every input, all outputs at once.

``IG[b, i, j] = (x_i - x'_i) * integral_0^1 d fn_j(x' + a (x - x')) / d x_i da`` (Sundararajan et
al., 2017), indexed ``[sample, input, output]`` like the masks; completeness:
``IG[b].sum(0)`` approximates ``fn(x_b) - fn(x')``.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ..checks import check_finite, check_number

__all__ = ["integrated_gradients", "quadrature"]

QUADRATURE_METHODS = ("gausslegendre", "riemann_trapezoid", "riemann_middle", "riemann_left", "riemann_right")


def quadrature(steps: int, method: str = "gausslegendre") -> tuple[torch.Tensor, torch.Tensor]:
    """Nodes ``alpha`` in [0, 1] and weights (summing to 1) of a rule for ``integral_0^1 g``.

    The names are captum's, so that results can be compared rule for rule.

    Args:
        steps: the number of nodes (``riemann_trapezoid``: at least 2).
        method: one of ``QUADRATURE_METHODS``.

    Returns:
        ``(alphas [steps], weights [steps])``, float32.

    Raises:
        ValueError: too few steps, or an unknown method.

    Example:
        >>> alphas, weights = quadrature(2, "riemann_trapezoid")
        >>> alphas.tolist(), weights.tolist()
        ([0.0, 1.0], [0.5, 0.5])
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
    Completeness: ``IG[b].sum(0)`` approximates ``fn(x_b) - fn(x')``.

    Args:
        fn: maps a batch ``[B, d]`` to ``[B, n]`` and treats rows independently.
        x: inputs ``[B, d]``.
        baseline: the null input ``x'`` ``[d]`` (zeros by default).

    Keyword Args:
        steps: number of quadrature nodes on the path.
        method: quadrature rule, see :func:`quadrature`.
        chunk_size: path points per forward/backward pass (bounds memory).

    Returns:
        ``IG`` ``[B, d, n]``.

    Raises:
        ValueError: ``x`` not ``[B, d]``, NaN or inf in it, or a baseline of another shape.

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
