"""What a planner records about itself: its wall time per call and how flat its objective was."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["PlannerTimings", "TieCounter"]


@dataclass
class PlannerTimings:
    """Wall time of a planner's calls since its last ``reset()`` (see ``MPCPlanner.timings``).

    Example:
        >>> timings = PlannerTimings()
        >>> timings.add(2.0); timings.add(4.0)
        >>> timings.calls, timings.total_ms, timings.last_ms, timings.mean_ms
        (2, 6.0, 4.0, 3.0)
    """

    calls: int = 0
    total_ms: float = 0.0
    last_ms: float = math.nan

    @property
    def mean_ms(self) -> float:
        """Milliseconds per call (NaN before the first)."""
        return self.total_ms / self.calls if self.calls else math.nan

    def add(self, ms: float) -> None:
        self.calls += 1
        self.total_ms += ms
        self.last_ms = ms

    def reset(self) -> None:
        self.calls, self.total_ms, self.last_ms = 0, 0.0, math.nan


class TieCounter:
    """How flat a planner's objective is: the fraction of candidates that score the same as the
    best one, averaged over every refit since the last ``reset()`` (see ``MPCPlanner.ties``).

    Near 1 the objective cannot rank what the planner draws (a survival reward once survival is
    easy: cartpole's 1 per step alive), and the refit keeps arbitrary candidates; on a graded
    objective it is about ``1 / population``. The running sum stays on the device: only reading
    :attr:`fraction` synchronises.

    Example:
        >>> ties = TieCounter()
        >>> ties.add(torch.tensor([[15.0, 15.0, 15.0, 12.0]])); ties.add(torch.tensor([[1.0, 2.0, 3.0, 4.0]]))
        >>> ties.fraction, ties.count
        (0.5, 2)
    """

    def __init__(self) -> None:
        self.reset()

    def add(self, returns: torch.Tensor) -> None:
        """Count one refit's candidate scores ``[N, K]``."""
        fraction = (returns == returns.amax(-1, keepdim=True)).float().mean()
        self._sum = fraction if self._sum is None else self._sum + fraction
        self.count += 1

    @property
    def fraction(self) -> float:
        """The mean fraction of candidates tied with the best (NaN before the first refit)."""
        return math.nan if self._sum is None else self._sum.item() / self.count

    def reset(self) -> None:
        self._sum, self.count = None, 0
