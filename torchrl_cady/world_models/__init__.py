"""World models: CADY (and the PETS baseline) behind one TensorDict / tensor interface.

One vocabulary across the models: ``members`` (side-by-side copies of a model, an ensemble),
``member_propagation`` (how the members make one prediction, :data:`MEMBER_PROPAGATIONS`) and a
rollout's ``propagation`` (what a step moves to, :data:`STATE_PROPAGATIONS`).
"""
import warnings

from .base import GaussianWorldModel, WorldModelBase
from .cady import CADY_MASK_MODES, CADY_PRESETS, CADYWorldModel, default_hidden_sizes
from .common import UnfittedModelWarning
from .partial import PartialStateModel
from .pets import PETS_PRESETS, PETSWorldModel
from .rollout import MEMBER_PROPAGATIONS, STATE_PROPAGATIONS, RolloutMixin, TensorDictPredictor, as_world_model
from . import training
from .training import (LR_SCHEDULES, PATIENCE, FitResult, GaussianNLLLoss, as_transitions, fit_world_model,
                       make_optimizer)

__all__ = [
    "GaussianWorldModel", "WorldModelBase", "RolloutMixin", "TensorDictPredictor", "as_world_model",
    "STATE_PROPAGATIONS", "MEMBER_PROPAGATIONS", "CADYWorldModel", "CADY_PRESETS", "CADY_MASK_MODES",
    "default_hidden_sizes", "PETSWorldModel", "PartialStateModel", "PETS_PRESETS",
    "FitResult", "GaussianNLLLoss", "as_transitions", "fit_world_model",
    "make_optimizer", "UnfittedModelWarning", "PATIENCE", "LR_SCHEDULES",
]

#: Names renamed in 0.2: old name -> (new name, its value). They keep working for a release, with a
#: DeprecationWarning.
_RENAMED = {
    "PROPAGATION_MODES": ("STATE_PROPAGATIONS", STATE_PROPAGATIONS),
    "PROPAGATIONS": ("PETSWorldModel.member_propagations", PETSWorldModel.member_propagations),
    "LR_SCHEDULE": ("the default of fit_world_model(lr_schedule=...)", training.LR_SCHEDULE),
}


def __getattr__(name: str):
    if name in _RENAMED:
        new, value = _RENAMED[name]
        warnings.warn(f"{__name__}.{name} is renamed: use {new}", DeprecationWarning, stacklevel=2)
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
