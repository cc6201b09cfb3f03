"""MPC planners on world models: CEM and MPPI sharing one sampling / rollout / scoring loop."""
from .base import MPCPlanner, TensorDictPredictor, action_bounds, as_predictor
from .cem import CEMPlanner
from .mppi import MPPIPlanner

__all__ = ["MPCPlanner", "CEMPlanner", "MPPIPlanner", "TensorDictPredictor", "as_predictor", "action_bounds"]
