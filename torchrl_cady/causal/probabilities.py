"""The maps from aggregated attributions ``A`` ``[input, output]`` to edge probabilities ``p``.

:func:`edge_probabilities` is the paper's (how strong an edge is relative to its output's
strongest parent); :func:`detection_probabilities` says whether an edge exists, its attribution
against a null scale (the fit's noise, or the strongest shadow input's).
"""
from __future__ import annotations

import torch

__all__ = ["detection_probabilities", "edge_probabilities"]

#: ``estimator="shadow"``: p = 0.5 where an input's attribution is this many times the strongest
#: shadow's, and the slope of the sigmoid in log r (chosen on synthetic systems with 3 shadow
#: copies: docs/structure_quality.md).
SHADOW_THRESHOLD, SHADOW_SHARPNESS = 3.0, 3.0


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

    Returns:
        ``p`` ``[input, output]`` in ``[rho_min, 1 - rho_min]``.

    Raises:
        ValueError: ``rho_min`` outside (0, 0.5), other than 2-D or non-finite attributions, an
            unknown smoothing.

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


def detection_probabilities(
    attributions: torch.Tensor, noise: torch.Tensor, *, threshold: float = 1.0, sharpness: float = 2.0,
    rho_min: float = 0.02,
) -> torch.Tensor:
    """Edge probabilities that say whether an edge exists: its attribution against the fit's noise.

    ``p_ij = clip(sigmoid(sharpness * log(r_ij / threshold)), rho_min, 1 - rho_min)`` with
    ``r_ij = |A_ij| / noise_j``: an input's mean attribution to output ``j`` over the noise level of
    that output (the contribution model's own predictive standard deviation, in the same
    normalised units). A fitted model's dependence on a non-parent is part of its error, so it
    stays below the error's scale; a parent whose effect is several times the model's noise is
    there, however much stronger the output's other parents are. Nothing is divided by the
    column's strongest parent, so every parent that clears the noise gets ``1 - rho_min``.

    Args:
        attributions: non-negative aggregated attributions, ``[input, output]``.
        noise: the noise level of each output, ``[output]`` (positive).

    Keyword Args:
        threshold: the ratio ``r`` at which ``p = 0.5``.
        sharpness: slope of the sigmoid in ``log r``; 2 puts ``p = 0.98`` at ``r = 7 threshold``
            and ``p = 0.02`` at ``r = threshold / 7``.
        rho_min: the clip bound, in (0, 0.5).

    Returns:
        ``p`` ``[input, output]`` in ``[rho_min, 1 - rho_min]``.

    Raises:
        ValueError: ``rho_min`` outside (0, 0.5), mismatched shapes, non-finite values, noise levels
            not positive, or ``threshold`` / ``sharpness`` not positive.

    Example:
        >>> a = torch.tensor([[8.0, 0.001], [0.5, 0.002]])  # input 1 -> output 0 is 16x weaker, but real
        >>> detection_probabilities(a, torch.tensor([0.05, 0.01]))
        tensor([[0.9800, 0.0200],
                [0.9800, 0.0385]])
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    if attributions.dim() != 2 or noise.shape != attributions.shape[1:]:
        raise ValueError(f"attributions must be [inputs, outputs] and noise [outputs], got shapes "
                         f"{list(attributions.shape)} and {list(noise.shape)}")
    if not (torch.isfinite(attributions).all() and torch.isfinite(noise).all()) or not bool((noise > 0).all()):
        raise ValueError("attributions must be finite and the noise levels finite and positive")
    if threshold <= 0 or sharpness <= 0:
        raise ValueError(f"threshold and sharpness must be positive, got {threshold} and {sharpness}")
    ratio = attributions.abs() / (threshold * noise)
    logit = sharpness * ratio.clamp_min(torch.finfo(ratio.dtype).tiny).log()
    return torch.sigmoid(logit).clamp(rho_min, 1.0 - rho_min)
