"""Systems with known answers, for tests and benchmarks of causal-structure estimation.

:mod:`~torchrl_cady.testing.synthetic_systems`: dynamical systems with known sparse causal graphs
(``SYSTEMS``, ``random_system``), their transitions drawn i.i.d. as random-action data.
"""
from .synthetic_systems import SYSTEMS, SyntheticSystem, Term, random_system

__all__ = ["SYSTEMS", "SyntheticSystem", "Term", "random_system"]
