"""Fitting a world model on transitions, and the Gaussian-NLL ``LossModule``."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from torch.autograd.graph import increment_version
from torchrl.data import ReplayBuffer
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

from .base import GaussianWorldModel
from ..checks import check_finite, check_number, transition_fields

__all__ = ["as_transitions", "fit_world_model", "make_optimizer", "FitResult", "GaussianNLLLoss", "PATIENCE",
           "LR_SCHEDULE", "LR_SCHEDULES"]

NEXT_OBS = ("next", "observation")

#: Default ``patience`` of :func:`fit_world_model` (docs/structure_quality.md has the measurement).
PATIENCE = 5

#: ``lr_schedule`` options of :func:`fit_world_model`: ``"constant"`` (the paper's Adam) and
#: ``"cosine"`` (a half cosine from the learning rate down to 1% of it).
LR_SCHEDULES = ("constant", "cosine")
COSINE_FLOOR = 0.01
#: Default ``lr_schedule`` of :func:`fit_world_model`: from-scratch fits settle 10-100x closer to
#: deterministic dynamics, and Cartpole's weakest edge is found (docs/structure_quality.md, session 23).
LR_SCHEDULE = "cosine"


#: ``nonfinite`` options of :func:`fit_world_model` and ``fit_cady``.
_NONFINITE = ("raise", "drop")


def _lr_factor(schedule: str, epoch: int, epochs: int) -> float:
    """The learning rate of ``epoch`` (0-based) over the one the fit started with."""
    if schedule == "constant":
        return 1.0
    return COSINE_FLOOR + (1.0 - COSINE_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * epoch / epochs))


def as_transitions(data: TensorDictBase | ReplayBuffer, *, obs_key="observation", action_key="action",
                   next_obs_key=NEXT_OBS) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(obs, action, next_obs)`` as flat ``[N, dim]`` tensors from a TensorDict or a replay buffer."""
    obs, action, next_obs = (t.float() for t in transition_fields(data, (obs_key, action_key, next_obs_key)))
    for name, t in (("observation", obs), ("action", action), ("next observation", next_obs)):
        check_finite(name, t)
    return obs, action, next_obs


def _entry_names(model, kind: str, dim: int) -> list[str]:
    """The model's names of ``dim`` state or action entries (``kind``), else ``kind[i]``."""
    names = getattr(model, f"{kind}_names", None)
    if names is not None and len(names) == dim:
        return list(names)
    return [f"{kind}[{i}]" for i in range(dim)]


def _finite_transitions(data: TensorDictBase | ReplayBuffer, *, nonfinite: str, model=None) -> TensorDictBase:
    """``data`` as one flat TensorDict, refused (``nonfinite="raise"``: the first non-finite
    transition's index and entries, named by ``model``, the count and the option) or without its
    non-finite transitions (``"drop"``)."""
    if nonfinite not in _NONFINITE:
        raise ValueError(f"nonfinite must be one of {_NONFINITE}, got {nonfinite!r}")
    if isinstance(data, ReplayBuffer) and len(data):
        data = data[:]
    fields = transition_fields(data, ("observation", "action", NEXT_OBS))
    data = data.reshape(-1)
    bad = torch.stack([~torch.isfinite(t).all(-1) for t in fields]).any(0)
    if not bad.any():
        return data
    count, first = int(bad.sum()), int(bad.nonzero()[0])
    if nonfinite == "drop":
        if data.numel() != bad.numel():
            raise ValueError(f"nonfinite='drop' needs data whose batch dimensions hold the {bad.numel()} transitions, "
                             f"got batch size {tuple(data.batch_size)}")
        if count == bad.numel():
            raise ValueError(f"all {count} transitions hold NaN or inf values: nothing is left to fit on")
        return data[~bad]
    obs, action, next_obs = fields
    states, actions = _entry_names(model, "state", obs.shape[-1]), _entry_names(model, "action", action.shape[-1])
    where = [f"{field} {', '.join(names[i] for i in (~torch.isfinite(t[first])).nonzero().flatten().tolist())}"
             for field, t, names in (("observation", obs, states), ("action", action, actions),
                                     ("next observation", next_obs, states)) if not torch.isfinite(t[first]).all()]
    raise ValueError(f"{count} of {bad.numel()} transitions hold NaN or inf values, the first at index {first} "
                     f"({'; '.join(where)}); fix the data, or pass nonfinite='drop' to fit on the finite transitions only")


def make_optimizer(model: torch.nn.Module, *, lr: float = 3e-3, weight_decay: float = 0.0) -> torch.optim.Adam:
    """The Adam that :func:`fit_world_model` creates: PyTorch's fused kernel where it has one (CPU
    and CUDA parameters), one kernel per step for all parameters instead of a dozen per parameter.

    The world models here have ten or so small parameter tensors, so the per-parameter loop of the
    default Adam was a fifth to a third of a Cartpole training step (``benchmarks/fitting.py``,
    docs/compute.md). Same update rule; its rounding differs from the default implementation's in
    the last bits. The fused kernel writes the parameters without bumping their autograd version
    counters, which is how CADY's inference caches (the folded planning step, the block-diagonal
    decoders) notice new weights, so every step of this optimiser bumps them itself (a step
    post-hook; about a microsecond). Training with a fused optimiser of your own, or writing
    ``param.data`` in place, needs the same: ``torch.autograd.graph.increment_version(list(model.parameters()))``.

    Example:
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> make_optimizer(CADYWorldModel(2, 1), lr=1e-3).defaults["fused"]
        True
    """
    params = list(model.parameters())
    fused = bool(params) and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
    optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=fused or None)
    if fused:
        optimizer.register_step_post_hook(_bump_versions)
    return optimizer


def _bump_versions(optimizer: torch.optim.Optimizer, args, kwargs) -> None:
    """Step post-hook of a fused optimiser: mark its parameters modified (see :func:`make_optimizer`)."""
    increment_version([p for group in optimizer.param_groups for p in group["params"]])


@dataclass
class FitResult:
    """What :func:`fit_world_model` did: per-epoch mean training loss, last validation NLL, optimiser."""

    train_losses: list[float] = field(default_factory=list)
    val_loss: float | None = None
    optimizer: torch.optim.Optimizer | None = None

    @property
    def epochs(self) -> int:
        return len(self.train_losses)


def fit_world_model(
    model: GaussianWorldModel,
    data: TensorDictBase | ReplayBuffer,
    *,
    epochs: int = 64,
    batch_size: int = 8,
    lr: float = 3e-3,
    lr_schedule: str = LR_SCHEDULE,
    weight_decay: float = 0.0,
    tol: float = 1e-3,
    patience: int = PATIENCE,
    val_fraction: float = 0.0,
    optimizer: torch.optim.Optimizer | None = None,
    fit_normalizers: bool = True,
    generator: torch.Generator | None = None,
    progress: bool = True,
    nonfinite: str = "raise",
) -> FitResult:
    """Fit ``model`` by minibatch Gaussian NLL: Adam 3e-3, batch 8, <= 64 epochs (the paper's), a decaying rate.

    Training stops early once the mean epoch loss has changed by less than ``tol`` for
    ``patience`` epochs in a row (``patience=1`` is the paper's rule: the first such epoch stops
    it, so one lucky epoch can end a fit whose loss is still falling). Every minibatch
    draws fresh causal masks from the model's structure (a batch of 8 means frequent resampling).
    Pass the ``optimizer`` of a previous :class:`FitResult` (and the same model) to warm-start.

    Args:
        model: a :class:`GaussianWorldModel` (CADY or PETS).
        data: a TensorDict or replay buffer with ``observation``, ``action``, ``("next", "observation")``.

    Keyword Args:
        epochs: maximum number of passes over the training split.
        batch_size: minibatch size.
        lr, weight_decay: Adam's settings (:func:`make_optimizer`; ignored when ``optimizer`` is given).
        lr_schedule: ``"cosine"`` (default :data:`LR_SCHEDULE`) or ``"constant"`` (the paper's).
            Under ``"cosine"`` epoch ``e`` of ``epochs`` runs at the starting rate times
            ``0.01 + 0.99 (1 + cos(pi e / epochs)) / 2``, so the last epochs take small steps and
            settle near a minimum instead of around it (an early stop ends the fit wherever the
            decay is). The starting rate is ``lr``, or a given ``optimizer``'s own, which it holds
            again when the fit returns. Short warm-started refits, as in the recipes, did better
            with ``"constant"`` (docs/recipes.md, session 23).
        tol: early-stopping threshold on the change of the epoch loss.
        patience: consecutive epochs of a change below ``tol`` that stop the fit (1: the
            paper's rule; default :data:`PATIENCE`, measured in docs/structure_quality.md).
        val_fraction: share of the data held out; its NLL is reported in ``val_loss``.
        optimizer: an optimiser over ``model``'s parameters to continue with.
        fit_normalizers: refit input/output statistics on the training split first.
        generator: RNG for the split and the shuffling.
        progress: show a tqdm bar over epochs.
        nonfinite: ``"raise"`` (default) refuses data holding NaN or inf, naming the transition,
            its entries and the count; ``"drop"`` fits on the finite transitions only.

    Example:
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> g = torch.Generator().manual_seed(0)
        >>> obs = torch.randn(64, 2, generator=g); act = torch.randn(64, 1, generator=g)
        >>> data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + 0.1 * act}, [64])
        >>> result = fit_world_model(CADYWorldModel(2, 1), data, epochs=3, progress=False, generator=g)
        >>> result.epochs
        3
    """
    epochs = check_number("epochs", epochs, low=1, integer=True)
    batch_size = check_number("batch_size", batch_size, low=1, integer=True)
    for name, value in (("lr", lr), ("weight_decay", weight_decay), ("tol", tol)):
        check_number(name, value, low=0.0)
    if isinstance(patience, bool) or int(patience) != patience or patience < 1:
        raise ValueError(f"patience must be a positive integer (1: stop at the first small change), got {patience!r}")
    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    data = _finite_transitions(data, nonfinite=nonfinite, model=model)
    device, dtype = model.input_normalizer.mean.device, model.input_normalizer.mean.dtype
    obs, action, next_obs = (t.to(device, dtype) for t in as_transitions(data))
    n = obs.shape[0]
    perm = torch.randperm(n, generator=generator).to(device)
    n_val = int(round(val_fraction * n))
    if n - n_val < 1:
        raise ValueError(f"no training data left after holding out {n_val} of {n} transitions")
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    if fit_normalizers:
        model.fit_normalizers(obs[train_idx], action[train_idx], next_obs[train_idx])
    if optimizer is None:
        optimizer = make_optimizer(model, lr=lr, weight_decay=weight_decay)
    result = FitResult(optimizer=optimizer)
    start_lrs = [group["lr"] for group in optimizer.param_groups]
    model.train()
    bar = tqdm(range(epochs), desc=f"fit {type(model).__name__}", leave=False, disable=not progress)
    previous, calm = None, 0
    try:
        for epoch in bar:
            for group, start in zip(optimizer.param_groups, start_lrs):
                group["lr"] = start * _lr_factor(lr_schedule, epoch, epochs)
            order = train_idx[torch.randperm(train_idx.numel(), generator=generator).to(device)]
            total = 0.0
            for batch in order.split(batch_size):
                loss = model.loss(obs[batch], action[batch], next_obs[batch])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += loss.item() * batch.numel()
            epoch_loss = total / order.numel()
            if epoch_loss != epoch_loss:
                raise FloatingPointError("the training loss became NaN; lower the learning rate or check the data")
            result.train_losses.append(epoch_loss)
            bar.set_postfix(loss=f"{epoch_loss:.4f}")
            calm = calm + 1 if previous is not None and abs(previous - epoch_loss) < tol else 0
            if calm >= patience:
                break
            previous = epoch_loss
    finally:  # a warm-started optimiser keeps its own rate
        for group, start in zip(optimizer.param_groups, start_lrs):
            group["lr"] = start
    model.eval()
    if n_val:
        with torch.no_grad():
            result.val_loss = model.loss(obs[val_idx], action[val_idx], next_obs[val_idx]).item()
    return result


class GaussianNLLLoss(LossModule):
    """The world models' training loss as a torchrl ``LossModule``: writes ``loss_nll``.

    Reads ``observation``, ``action`` and ``("next", "observation")``; the NLL is the one
    :meth:`GaussianWorldModel.loss` computes (normalised delta, bound penalty included), so
    :func:`fit_world_model` and this module train the same objective.

    Example:
        >>> from torchrl_cady.world_models import CADYWorldModel
        >>> loss_fn = GaussianNLLLoss(CADYWorldModel(2, 1))
        >>> td = TensorDict({"observation": torch.zeros(4, 2), "action": torch.zeros(4, 1),
        ...                  ("next", "observation"): torch.ones(4, 2)}, [4])
        >>> sorted(loss_fn(td).keys())
        ['loss_nll']
    """

    def __init__(self, world_model: GaussianWorldModel) -> None:
        super().__init__()
        self.world_model = world_model

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, action, next_obs = as_transitions(tensordict)
        mask = None
        if self.world_model.mask_key is not None:
            mask = tensordict.get(self.world_model.mask_key, None)
            if mask is not None:
                mask = mask.reshape(-1, *mask.shape[-2:])
        return TensorDict({"loss_nll": self.world_model.loss(obs, action, next_obs, mask)}, [])
