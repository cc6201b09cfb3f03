"""Adaptation within an episode: detect a change in the dynamics, re-estimate the structure online."""
from .detector import ChangeDetector, cusum_threshold, transition_nll

__all__ = ["ChangeDetector", "cusum_threshold", "transition_nll"]
