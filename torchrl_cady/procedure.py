"""The paper's two-phase procedure in one call: fit f^C, estimate the structure, fit f^D.

It sits above :mod:`~torchrl_cady.world_models` and :mod:`~torchrl_cady.causal`, the two things it
joins, so that neither has to know the other's fitting.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from .causal import CausalStructure, estimate_causal_structure, shadow_copies, with_shadow_inputs
from .world_models import FitResult, fit_world_model
from .world_models.training import _finite_transitions

__all__ = ["CADYFit", "fit_cady"]


@dataclass
class CADYFit:
    """What :func:`fit_cady` did: the estimated structure and both fits (their optimisers too)."""

    structure: CausalStructure
    contribution: FitResult
    dynamics: FitResult | None


def fit_cady(
    contribution_model,
    dynamics_model,
    data: TensorDictBase | ReplayBuffer,
    *,
    fit: Mapping[str, Any] | None = None,
    dynamics_fit: Mapping[str, Any] | None = None,
    estimate: Mapping[str, Any] | None = None,
    attribute: TensorDictBase | ReplayBuffer | None = None,
    optimizers: tuple[torch.optim.Optimizer | None, torch.optim.Optimizer | None] = (None, None),
    generator: torch.Generator | None = None,
    progress: bool = False,
    nonfinite: str = "raise",
) -> CADYFit:
    """Fit ``f^C`` on ``data``, estimate ``p`` from its attributions, then fit ``f^D`` under ``p``.

    1. :func:`~torchrl_cady.world_models.fit_world_model` on the fully wired ``contribution_model``
       (built with shadow inputs for ``estimate=dict(estimator="shadow")``: it is then fitted on
       :func:`~torchrl_cady.causal.with_shadow_inputs` of ``data``, drawn with ``generator``);
    2. :func:`~torchrl_cady.causal.estimate_causal_structure` on it, and
       ``dynamics_model.structure.set_probs(p)``;
    3. :func:`~torchrl_cady.world_models.fit_world_model` on ``dynamics_model``, which draws its
       masks from ``p`` in its own mask mode.

    Pass the previous call's optimisers (``result.contribution.optimizer``,
    ``result.dynamics.optimizer``) to warm-start both fits, as the MBRL recipe does every trial.

    Args:
        contribution_model: ``f^C``, a :class:`~torchrl_cady.world_models.CADYWorldModel` built with
            ``structure=CausalStructure.full(...)``.
        dynamics_model: ``f^D``, a CADY model over the same variables; ``None`` stops after step 2.
        data: transitions: a TensorDict or a torchrl replay buffer (read once).

    Keyword Args:
        fit: keyword arguments of both fits (``epochs``, ``batch_size``, ``lr``, ...).
        dynamics_fit: keyword arguments of f^D's fit that differ from ``fit`` (e.g.
            ``dict(weight_decay=0.0)``: Adam's coupled L2, there to quiet f^C's attributions to
            non-edges, moves every weight whose data gradient is smaller than it by about ``lr`` a
            step, and f^D's decoders, each reading a few gated latents, can collapse to exactly 0
            under it; docs/recipes.md, Pusher).
        estimate: keyword arguments of the estimate (``steps``, ``rho_min``, ``max_samples``,
            ``estimator="paper"``, ``"noise_floor"`` or ``"shadow"``, ...).
        attribute: the transitions whose attributions give ``p`` (default ``data``). A planner
            that controls the system well collects calm data, whose small deviations Integrated
            Gradients barely credits: the MBRL recipe can pass its random-action transitions here
            (``model.ig_data=random``, docs/cartpole_ablation.md).
        optimizers: ``(f^C's, f^D's)`` optimisers to continue with, or ``None`` each.
        generator: the RNG of the splits, the shuffling and the attributed subset.
        progress: tqdm bars over the epochs of each fit.
        nonfinite: ``"raise"`` (default) refuses ``data`` or ``attribute`` holding NaN or inf,
            naming the transition, its entries and the count; ``"drop"`` leaves those transitions out.

    Example:
        >>> from tensordict import TensorDict
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> g = torch.Generator().manual_seed(0)
        >>> obs, act = torch.randn(128, 2, generator=g), torch.randn(128, 1, generator=g)
        >>> data = TensorDict({"observation": obs, "action": act,
        ...                    ("next", "observation"): obs + 0.1 * act.expand(128, 2)}, [128])
        >>> names = dict(state_names=["x", "v"], action_names=["u"])
        >>> f_c = CADYWorldModel(**names, structure=CausalStructure.full(**names))
        >>> f_d = CADYWorldModel(**names)
        >>> result = fit_cady(f_c, f_d, data, fit=dict(epochs=2), generator=g)
        >>> bool(torch.equal(f_d.structure.probs, result.structure.probs)), result.dynamics.epochs
        (True, 2)
    """
    fit, estimate = dict(fit or {}), dict(estimate or {})
    fit_d = {**fit, **dict(dynamics_fit or {})}
    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise ValueError("the replay buffer is empty")
        data = data[:]  # read once, for both fits and the attributions
    names = dynamics_model if dynamics_model is not None else contribution_model  # f^C's actions may hold shadows
    data = _finite_transitions(data, nonfinite=nonfinite, model=names)
    if attribute is not None:
        attribute = _finite_transitions(attribute, nonfinite=nonfinite, model=names)
    data_c = data
    if estimate.get("estimator") == "shadow":
        data_c = with_shadow_inputs(data, copies=shadow_copies(contribution_model.structure), generator=generator,
                                    observation_index=getattr(contribution_model, "modelled_index", None))
    contribution = fit_world_model(contribution_model, data_c, optimizer=optimizers[0], generator=generator,
                                   progress=progress, **fit)
    structure = estimate_causal_structure(contribution_model, data if attribute is None else attribute,
                                          generator=generator, **estimate)
    dynamics = None
    if dynamics_model is not None:
        dynamics_model.structure.set_probs(structure)  # names compared too
        dynamics = fit_world_model(dynamics_model, data, optimizer=optimizers[1], generator=generator,
                                   progress=progress, **fit_d)
    return CADYFit(structure, contribution, dynamics)
