"""Causal structure: the edge-probability distribution, its estimation and the mask sampler."""
from .estimation import (ESTIMATORS, detection_probabilities, edge_probabilities, estimate_causal_structure,
                         integrated_gradients, quadrature)
from .mask_sampler import CausalMaskSampler
from .structure import MASK_MODES, CausalStructure, auroc

__all__ = [
    "CausalMaskSampler", "CausalStructure", "ESTIMATORS", "MASK_MODES", "auroc", "detection_probabilities",
    "edge_probabilities", "estimate_causal_structure", "integrated_gradients", "quadrature",
]
