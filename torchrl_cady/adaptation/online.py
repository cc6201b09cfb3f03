"""Online re-estimation after a change: the two-phase procedure again, warm, on a recent window."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from tensordict import TensorDictBase

from torchrl_cady import CADYFit, estimate_causal_structure, fit_world_model
from torchrl_cady.world_models import as_transitions

__all__ = ["ADAPT_FIT", "AdaptationFit", "adapt_cady", "window_with_history"]

#: The refits' defaults: a fixed number of epochs (no early stop on a few dozen transitions) at a
#: rate above the recipes' 3e-3, which left a removed edge's p at 0.33-0.82 after 20 epochs where
#: 1e-2 took it to 0.22-0.42 (paper's map) and 0.02-0.03 (noise_floor), 5 seeds (tests' system).
ADAPT_FIT = dict(epochs=20, batch_size=8, lr=1e-2, tol=0.0, lr_schedule="constant")


@dataclass
class AdaptationFit(CADYFit):
    """What :func:`adapt_cady` did: :class:`~torchrl_cady.CADYFit`'s fields, and the wall seconds
    of each phase (``"fit_c"``, ``"estimate"``, ``"fit_d"``)."""

    seconds: dict[str, float] = field(default_factory=dict)


def window_with_history(window: TensorDictBase, history: TensorDictBase | None, history_fraction: float, *,
                        generator: torch.Generator | None = None) -> TensorDictBase:
    """The window, plus transitions drawn from ``history`` so that they make up
    ``history_fraction`` of the result (``0``: the window alone).

    Example:
        >>> from tensordict import TensorDict
        >>> w, h = TensorDict(a=torch.ones(30), batch_size=[30]), TensorDict(a=torch.zeros(500), batch_size=[500])
        >>> window_with_history(w, h, 0.25).numel()
        40
    """
    if not 0.0 <= history_fraction < 1.0:
        raise ValueError(f"history_fraction must lie in [0, 1), got {history_fraction!r}")
    if history is None or history_fraction == 0.0 or history.batch_size.numel() == 0:
        return window
    count = min(history.batch_size.numel(), round(window.batch_size.numel() * history_fraction / (1.0 - history_fraction)))
    drawn = history.reshape(-1)[torch.randperm(history.batch_size.numel(), generator=generator)[:count]]
    return torch.cat([window.reshape(-1).select(*window.keys(True, True)).to(drawn.device),
                      drawn.select(*window.keys(True, True))])


def adapt_cady(
    contribution_model,
    dynamics_model,
    window: TensorDictBase,
    *,
    history: TensorDictBase | None = None,
    history_fraction: float = 0.0,
    fit: Mapping[str, Any] | None = None,
    dynamics_fit: Mapping[str, Any] | None = None,
    estimate: Mapping[str, Any] | None = None,
    optimizers: tuple[torch.optim.Optimizer | None, torch.optim.Optimizer | None] = (None, None),
    generator: torch.Generator | None = None,
) -> AdaptationFit:
    """Refit ``f^C`` warm on ``window``, re-estimate ``p`` from it, refit ``f^D`` warm under the new ``p``.

    The counterpart of :func:`~torchrl_cady.fit_cady` for a change seen in the last transitions:

    1. ``f^C`` is fitted further on the window (its normalisers refitted there, so the
       attributions' null input is the window's mean and an input that no longer varies, such
       as a frozen sensor, gets no attribution);
    2. :func:`~torchrl_cady.estimate_causal_structure` on the window, and
       ``dynamics_model.structure.set_probs(p)``;
    3. ``f^D`` is fitted further on the window under the new ``p``, its normalisers kept (the
       planner's model keeps the scale it was trained at).

    Both models change in place, so a planner holding ``f^D`` plans with the new model at its next
    call. Older data is excluded by default; ``history_fraction`` mixes some back in
    (:func:`window_with_history`), which slows the fall of a removed edge's ``p``
    (docs/adaptation.md).

    Args:
        contribution_model: ``f^C``, fitted (e.g. by :func:`~torchrl_cady.fit_cady`).
        dynamics_model: ``f^D``, a CADY model over the same variables.
        window: the recent transitions (after the change), a TensorDict ``[T]``.

    Keyword Args:
        history: older transitions to mix in (``history_fraction > 0``).
        history_fraction: their share of each refit's data, in ``[0, 1)``. Default 0.
        fit: keyword arguments of both refits (:data:`ADAPT_FIT` by default, these override it).
        dynamics_fit: those of f^D's refit that differ from ``fit``.
        estimate: keyword arguments of the estimate (``steps``, ``rho_min``, ``estimator``, ...).
        optimizers: ``(f^C's, f^D's)`` optimisers to continue with; ``None`` each: fresh Adam.
        generator: the RNG of the history draw, the shuffling and the attributed subset.

    Returns:
        an :class:`AdaptationFit`: the new structure, both fits and each phase's seconds.

    Raises:
        ValueError: an empty window, a ``history_fraction`` outside ``[0, 1)``, the shadow
            estimator (its f^C reads shadow inputs that a window refit would have to redraw).

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_cady import CausalStructure, CADYWorldModel, fit_cady
        >>> _ = torch.manual_seed(0)
        >>> g = torch.Generator().manual_seed(0)
        >>> def system(n, u_moves_v):  # x' = x + 0.1 u;  v' = v + 0.1 x (+ 0.1 u before the change)
        ...     obs, act = torch.randn(n, 2, generator=g), torch.randn(n, 1, generator=g)
        ...     delta = torch.cat([0.1 * act, 0.1 * obs[:, :1] + 0.1 * u_moves_v * act], -1)
        ...     next_obs = obs + delta + 0.01 * torch.randn(n, 2, generator=g)
        ...     return TensorDict({"observation": obs, "action": act, ("next", "observation"): next_obs}, [n])
        >>> names = dict(state_names=["x", "v"], action_names=["u"])
        >>> f_c = CADYWorldModel(**names, structure=CausalStructure.full(**names))
        >>> f_d = CADYWorldModel(**names)
        >>> estimate = dict(estimator="noise_floor")
        >>> before = fit_cady(f_c, f_d, system(256, 1.0), fit=dict(epochs=8), estimate=estimate, generator=g)
        >>> after = adapt_cady(f_c, f_d, system(64, 0.0), estimate=estimate, generator=g)  # u -> v (row 2, column 1) removed
        >>> bool(before.structure.probs[2, 1] > 0.8), bool(after.structure.probs[2, 1] < 0.1), after.dynamics.epochs
        (True, True, 20)
    """
    if window.batch_size.numel() == 0:
        raise ValueError("the window holds no transitions")
    estimate = dict(estimate or {})
    if estimate.get("estimator") == "shadow":
        raise ValueError("adapt_cady does not support estimator='shadow'; use 'paper' or 'noise_floor'")
    fit = {**ADAPT_FIT, **dict(fit or {})}
    fit_d = {**fit, **dict(dynamics_fit or {})}
    window = window.reshape(-1)
    as_transitions(window)  # NaN or inf refused here, with the field named
    data = window_with_history(window, history, history_fraction, generator=generator)
    seconds, t0 = {}, time.perf_counter()
    contribution = fit_world_model(contribution_model, data, optimizer=optimizers[0], fit_normalizers=True,
                                   generator=generator, progress=False, **fit)
    seconds["fit_c"], t0 = time.perf_counter() - t0, time.perf_counter()
    structure = estimate_causal_structure(contribution_model, window, generator=generator, **estimate)
    dynamics_model.structure.set_probs(structure)
    seconds["estimate"], t0 = time.perf_counter() - t0, time.perf_counter()
    dynamics = fit_world_model(dynamics_model, data, optimizer=optimizers[1], fit_normalizers=False,
                               generator=generator, progress=False, **fit_d)
    seconds["fit_d"] = time.perf_counter() - t0
    return AdaptationFit(structure, contribution, dynamics, seconds)
