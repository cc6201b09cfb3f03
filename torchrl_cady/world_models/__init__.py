"""World models: CADY (and the PETS baseline) behind one TensorDict / tensor interface."""
from .base import GaussianWorldModel, WorldModelBase
from .common import UnfittedModelWarning
from .cady import CADY_MASK_MODES, CADY_PRESETS, MEMBER_PROPAGATIONS, CADYWorldModel, default_hidden_sizes
from .partial import PartialStateModel
from .pets import PETS_PRESETS, PROPAGATIONS, PETSWorldModel
from .rollout import PROPAGATION_MODES, RolloutMixin, TensorDictPredictor, as_world_model
from .training import (LR_SCHEDULE, LR_SCHEDULES, PATIENCE, FitResult, GaussianNLLLoss, as_transitions, fit_world_model,
                       make_optimizer)

__all__ = [
    "GaussianWorldModel", "WorldModelBase", "RolloutMixin", "TensorDictPredictor", "as_world_model",
    "PROPAGATION_MODES", "CADYWorldModel", "CADY_PRESETS", "CADY_MASK_MODES", "MEMBER_PROPAGATIONS",
    "default_hidden_sizes",
    "PETSWorldModel", "PartialStateModel", "PETS_PRESETS",
    "PROPAGATIONS", "FitResult", "GaussianNLLLoss", "as_transitions", "fit_world_model",
    "make_optimizer", "UnfittedModelWarning", "PATIENCE", "LR_SCHEDULE", "LR_SCHEDULES",
]
