"""Causal structure: the edge-probability distribution, its estimation and the mask sampler."""
from .estimation import (ESTIMATORS, attributions_and_null, detection_probabilities, edge_probabilities,
                         estimate_causal_structure, integrated_gradients, quadrature, shadow_copies, shadow_names,
                         with_shadow_inputs)
from .mask_sampler import CausalMaskSampler
from .structure import MASK_MODES, CausalStructure, auroc

__all__ = [
    "CausalMaskSampler", "CausalStructure", "ESTIMATORS", "MASK_MODES", "attributions_and_null", "auroc",
    "detection_probabilities", "edge_probabilities", "estimate_causal_structure", "integrated_gradients", "quadrature",
    "shadow_copies", "shadow_names", "with_shadow_inputs",
]
