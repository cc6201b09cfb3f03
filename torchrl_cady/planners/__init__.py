"""MPC planners on world models: CEM and MPPI sharing one sampling / rollout / scoring loop."""
from .base import PARTICLE_REDUCTIONS, MPCPlanner, PlannerTimings, TieCounter, action_bounds
from .cem import CEMPlanner
from .mppi import MPPIPlanner

__all__ = ["MPCPlanner", "CEMPlanner", "MPPIPlanner", "PARTICLE_REDUCTIONS", "PlannerTimings", "TieCounter",
           "action_bounds"]


def __getattr__(name: str):
    # TensorDictPredictor and as_predictor moved to torchrl_cady.world_models (with a warning).
    from . import base

    return getattr(base, name)
