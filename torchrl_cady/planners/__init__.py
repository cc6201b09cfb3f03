"""MPC planners on world models: CEM and MPPI share one sampling loop (:mod:`.base`) and one scoring
of candidates (:mod:`.scoring`), and differ only in how they refit the sampling distribution."""
from .base import MPCPlanner, action_bounds
from .cem import CEMPlanner
from .diagnostics import PlannerTimings, TieCounter
from .mppi import MPPIPlanner
from .scoring import PARTICLE_REDUCTIONS, particle_spread, score_candidates

__all__ = ["MPCPlanner", "CEMPlanner", "MPPIPlanner", "PARTICLE_REDUCTIONS", "PlannerTimings", "TieCounter",
           "action_bounds", "particle_spread", "score_candidates"]
