"""torchrl_cady: CADY (CAusally-informed DYnamics) for model-based RL with TorchRL.

Where things live:

- :mod:`torchrl_cady.world_models`: :class:`CADYWorldModel` (and the PETS baseline), their loss
  and training;
- :mod:`torchrl_cady.causal`: :class:`CausalStructure`, :func:`estimate_causal_structure`
  (Integrated Gradients) and the :class:`CausalMaskSampler` transform;
- :mod:`torchrl_cady.planners`: CEM and MPPI planners, TorchRL policies;
- :mod:`torchrl_cady.envs`: tasks as data (:class:`~torchrl_cady.envs.TaskSpec` and the
  registry), the continuous cartpole, Pusher's reward, the differential-drive robot,
  perturbation transforms and the model-based env :class:`~torchrl_cady.envs.ModelEnv`;
- :func:`fit_cady`: the two-phase procedure (f^C, the structure, f^D) in one call.
"""
from .causal import CausalMaskSampler, CausalStructure, estimate_causal_structure
from .procedure import CADYFit, fit_cady
from .world_models import CADYWorldModel, GaussianNLLLoss, PETSWorldModel, fit_world_model

__all__ = [
    "CADYFit",
    "CADYWorldModel",
    "CausalMaskSampler",
    "CausalStructure",
    "GaussianNLLLoss",
    "PETSWorldModel",
    "estimate_causal_structure",
    "fit_cady",
    "fit_world_model",
]
__version__ = "0.2.0"
