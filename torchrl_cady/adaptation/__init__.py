"""Adaptation within an episode: detect a change in the dynamics, re-estimate the structure online."""
from .detector import ChangeDetector, cusum_threshold, transition_nll
from .online import ADAPT_FIT, AdaptationFit, adapt_cady, window_with_history

__all__ = ["ADAPT_FIT", "AdaptationFit", "ChangeDetector", "adapt_cady", "cusum_threshold", "transition_nll", "window_with_history"]
