"""Causal structure: the edge-probability distribution, its estimation and the mask sampler.

:mod:`.structure` (the distribution), :mod:`.estimation` (the entry point
:func:`estimate_causal_structure`), :mod:`.attribution` (Integrated Gradients),
:mod:`.probabilities` (the maps from attributions to ``p``), :mod:`.shadows` (the shadow inputs)
and :mod:`.mask_sampler` (the TorchRL transform).
"""
from .attribution import integrated_gradients, quadrature
from .estimation import ESTIMATORS, attributions_and_null, estimate_causal_structure
from .mask_sampler import CausalMaskSampler
from .probabilities import detection_probabilities, edge_probabilities
from .shadows import shadow_copies, shadow_names, with_shadow_inputs
from .structure import MASK_MODES, CausalStructure, auroc

__all__ = [
    "CausalMaskSampler", "CausalStructure", "ESTIMATORS", "MASK_MODES", "attributions_and_null", "auroc",
    "detection_probabilities", "edge_probabilities", "estimate_causal_structure", "integrated_gradients", "quadrature",
    "shadow_copies", "shadow_names", "with_shadow_inputs",
]
