"""Estimating the causal structure distribution from Integrated Gradients of a contribution model.

:func:`estimate_causal_structure` is the one entry point: attributions
(:mod:`~torchrl_cady.causal.attribution`), a null scale where the estimator needs one, and the map
to ``p`` (:mod:`~torchrl_cady.causal.probabilities`); the shadow inputs are
:mod:`~torchrl_cady.causal.shadows`'.
"""
from __future__ import annotations

import torch

from ..checks import as_dtype, check_finite, check_number, transition_fields
from .attribution import integrated_gradients
from .probabilities import SHADOW_SHARPNESS, SHADOW_THRESHOLD, detection_probabilities, edge_probabilities
from .shadows import _shadow_split, _shadows
from .structure import CausalStructure

__all__ = ["ESTIMATORS", "attributions_and_null", "estimate_causal_structure"]

#: The maps from attributions to edge probabilities that :func:`estimate_causal_structure` offers.
ESTIMATORS = ("paper", "noise_floor", "shadow")


def _observations_and_actions(data) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obs, action)`` of a TensorDict or replay buffer of transitions."""
    if isinstance(data, torch.Tensor):
        raise TypeError(
            "estimate_causal_structure(model, obs, action): pass the actions too, or a TensorDict / replay buffer"
        )
    return transition_fields(data, ("observation", "action"))


def _noise_level(model, x: torch.Tensor) -> torch.Tensor:
    """The model's predictive std of each normalised output, ``[n]``, averaged over the rows of ``x``
    (and over side-by-side members)."""
    with torch.no_grad():
        ones = torch.ones(model.structure.probs.shape, dtype=x.dtype, device=x.device)
        logvar = model.normalized_forward(x, ones)[1]
    return logvar.mul(0.5).exp().reshape(-1, logvar.shape[-1]).mean(0)


def attributions_and_null(contribution_model, obs, action=None, *, estimator: str = "paper", steps: int = 32,
                          method: str = "gausslegendre", max_samples: int | None = None,
                          generator: torch.Generator | None = None):
    """What :func:`estimate_causal_structure` maps to p, before the map: ``(A, null, action_names)``.

    ``A[i, j]`` is the mean ``|IG|`` of input ``i`` to output ``j`` over the (subsampled)
    transitions, for the real inputs only; ``null[j]`` is the scale an estimator compares it with:
    ``None`` for ``"paper"`` (it divides by the column's strongest parent itself), f^C's predictive
    std of output ``j`` for ``"noise_floor"``, the strongest shadow's attribution to output ``j``
    for ``"shadow"``. ``A / null`` is the ratio ``r`` the "does it exist" estimators threshold,
    which benchmarks record to choose thresholds with.

    Args:
        contribution_model, obs, action: as for :func:`estimate_causal_structure`.

    Keyword Args:
        estimator, steps, method, max_samples, generator: as for :func:`estimate_causal_structure`.

    Returns:
        ``(A [n + p, n], null [n] or None, the real action names)``.

    Raises:
        ValueError: as :func:`estimate_causal_structure`.
    """
    if max_samples is not None:
        check_number("max_samples", max_samples, low=1, integer=True)
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose from {ESTIMATORS}")
    if action is None:
        obs, action = _observations_and_actions(obs)
    # The input policy of torchrl_cady.checks: cast, and every row checked (not only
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
    action_names = structure.action_names
    if estimator == "shadow":
        action_names, copies = _shadow_split(structure)
        if action.shape[-1] == len(action_names):  # the real actions: draw the shadows afresh
            index = getattr(contribution_model, "modelled_index", None)  # a PartialStateModel's states
            action = torch.cat([action, _shadows(obs, action, copies, generator, index)], -1)
        elif action.shape[-1] != len(structure.action_names):
            raise ValueError(f"action has {action.shape[-1]} columns; the shadow model takes {len(action_names)} "
                             f"(the real actions) or {len(structure.action_names)} (with_shadow_inputs' data)")
    x = contribution_model.inputs(obs, action).detach()
    if max_samples is not None and x.shape[0] > max_samples:
        x = x[torch.randperm(x.shape[0], generator=generator)[:max_samples].to(x.device)]
    was_training = contribution_model.training
    contribution_model.eval()
    try:
        attributions = integrated_gradients(contribution_model.attributed_mean, x, steps=steps, method=method)
        attributions = attributions.abs().mean(0).detach()
        null = None
        if estimator == "noise_floor":
            null = _noise_level(contribution_model, x)
        elif estimator == "shadow":
            real = len(structure.state_names) + len(action_names)
            null = attributions[real:].amax(0).clamp_min(torch.finfo(attributions.dtype).tiny)
            attributions = attributions[:real]
    finally:
        contribution_model.train(was_training)
    return attributions, null, action_names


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
    estimator: str = "paper",
) -> CausalStructure:
    """Edge probabilities ``p^D`` from Integrated Gradients of a fitted contribution model ``f^C``.

    The second phase of the paper's procedure (the first fits ``f^C``, a
    :class:`~torchrl_cady.world_models.CADYWorldModel` with a ``CausalStructure.full`` structure).
    The attributed function is ``f^C``'s predicted mean in normalised input space under an
    all-ones mask (its ``attributed_mean``; with several members, their mean prediction), from
    the null input 0; the mean ``|IG|`` ``A`` over the transitions goes through the estimator's map:

    - ``"paper"`` (the default; the paper's Eq. 5, :func:`~torchrl_cady.causal.edge_probabilities`):
      how strong an edge is relative to its output's strongest parent,
      ``clip(cbrt(A_ij) / max_i cbrt(A_ij), rho_min, 1 - rho_min)``. It is the default because it
      keeps weak parents in f^D, which Pusher needs (docs/recipes.md).
    - ``"noise_floor"`` (:func:`~torchrl_cady.causal.detection_probabilities`): whether the edge
      exists, ``r_ij = A_ij / sigma_j`` against f^C's predictive std of output ``j``, ``p = 0.5`` at
      ``r = 1``.
    - ``"shadow"``: whether the edge exists, ``r_ij = A_ij / max_s A_sj`` against the strongest
      shadow input (``f^C`` fitted on :func:`~torchrl_cady.causal.with_shadow_inputs` transitions),
      ``p = clip(sigmoid(3 log(r / 3)), rho_min, 1 - rho_min)``. Pass the real transitions (fresh
      shadows are drawn with ``generator``) or ``with_shadow_inputs``' own; ``p`` is over the real
      variables.

    docs/structure_quality.md compares the three on systems with a known graph.

    Args:
        contribution_model: the fitted, fully wired ``f^C``.
        obs: the transitions' observations ``[N, n]``, or the transitions themselves: a
            TensorDict or a torchrl replay buffer with ``observation`` and ``action`` (what
            :func:`~torchrl_cady.world_models.fit_world_model` takes).
        action: the actions ``[N, p]`` when ``obs`` is a tensor.

    Keyword Args:
        steps, method: IG quadrature (defaults: 32-node Gauss-Legendre, exact for polynomials of
            degree 63 along the path).
        rho_min: the clip bound of ``p``, every estimator.
        smoothing: the paper's ``s`` (``"paper"`` only), see :func:`edge_probabilities`.
        max_samples: a random subset of at most this many transitions is attributed.
        generator: RNG of that subset (and of ``"shadow"``'s fresh shadows).
        estimator: ``"paper"``, ``"noise_floor"`` or ``"shadow"`` (:data:`ESTIMATORS`), see above.

    Returns:
        A :class:`~torchrl_cady.causal.CausalStructure` with ``f^C``'s variable names (the real
        ones, for ``"shadow"``).

    Raises:
        ValueError: an unknown estimator, ``rho_min`` outside (0, 0.5), no transitions, NaN or inf
            in them, an ``f^C`` that is not fully wired, or (``"shadow"``) one without shadow inputs.
        TypeError: ``obs`` a tensor without ``action``.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_cady.world_models import CADYWorldModel, fit_world_model
        >>> g = torch.Generator().manual_seed(0)
        >>> obs, act = torch.rand(600, 2, generator=g) * 2 - 1, torch.rand(600, 1, generator=g) * 2 - 1
        >>> delta = torch.stack([0.1 * obs[:, 1] + 0.01 * act[:, 0], 0.1 * act[:, 0]], -1)  # u -> x is weak
        >>> data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + delta}, [600])
        >>> names = dict(state_names=["x", "v"], action_names=["u"])
        >>> _ = torch.manual_seed(0)
        >>> f_c = CADYWorldModel(**names, structure=CausalStructure.full(**names), hidden_sizes=(16, 16))
        >>> _ = fit_world_model(f_c, data, epochs=16, batch_size=32, progress=False, generator=g)
        >>> ig = dict(max_samples=200, steps=8)  # a small, quick estimate
        >>> p = estimate_causal_structure(f_c, data, estimator="noise_floor", **ig).probs  # exists?
        >>> (p > 0.5).int()  # rows x, v, u; columns x', v': exactly the true graph
        tensor([[0, 0],
                [1, 0],
                [1, 1]], dtype=torch.int32)
        >>> bool(p[2, 0] > 0.85)  # u -> x, 10x weaker than v -> x, is there (0.90 here)
        True
        >>> estimate_causal_structure(f_c, data, **ig).probs[2, 0] < 0.9  # the paper's map: weaker than v, so lower
        tensor(True)
    """
    if not 0.0 < rho_min < 0.5:
        raise ValueError(f"rho_min must lie in (0, 0.5), got {rho_min}")
    attributions, null, action_names = attributions_and_null(
        contribution_model, obs, action, estimator=estimator, steps=steps, method=method,
        max_samples=max_samples, generator=generator)
    if estimator == "paper":
        probs = edge_probabilities(attributions, rho_min=rho_min, smoothing=smoothing)
    elif estimator == "noise_floor":
        probs = detection_probabilities(attributions, null, rho_min=rho_min)
    else:
        probs = detection_probabilities(attributions, null, threshold=SHADOW_THRESHOLD,
                                        sharpness=SHADOW_SHARPNESS, rho_min=rho_min)
    structure = contribution_model.structure
    return CausalStructure(probs.detach(), state_names=structure.state_names, action_names=action_names)
