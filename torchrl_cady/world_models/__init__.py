"""World models: CADY (and the PETS baseline) behind one TensorDict / tensor interface."""
from .base import GaussianWorldModel
from .cady import CADY_PRESETS, CADYWorldModel
from .partial import PartialStateModel
from .pets import PETS_PRESETS, PROPAGATIONS, PETSWorldModel
from .training import FitResult, GaussianNLLLoss, as_transitions, fit_world_model

__all__ = ["GaussianWorldModel", "CADYWorldModel", "CADY_PRESETS", "PETSWorldModel", "PartialStateModel", "PETS_PRESETS", "PROPAGATIONS", "FitResult", "GaussianNLLLoss", "as_transitions", "fit_world_model"]
