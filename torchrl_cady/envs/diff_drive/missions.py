"""Waypoint missions: a start pose, waypoints visited in order, a reach radius and a time limit.

A waypoint is reached when the robot's true position is within ``reach_radius`` of it; the next
one then becomes active (``next_waypoint``, the one reach rule of the env and its objective).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch

__all__ = ["MISSIONS", "Mission", "random_mission"]


@dataclasses.dataclass(frozen=True)
class Mission:
    """A waypoint mission: start pose, waypoints visited in order, reach radius, time limit.

    Args:
        waypoints: ``[(x, y), ...]`` in metres, at least one.
        start: the start pose ``(x, y, theta)``. Default the origin facing ``+x``.
        reach_radius: a waypoint is reached within this distance (metres). Default 0.3.
        max_steps: time limit in env steps (``dt`` each). Default 300.
        name: a label for plots.

    Example:
        >>> mission = Mission([(1.0, 0.0), (1.0, 1.0)], max_steps=50)
        >>> mission.waypoints, mission.start
        (((1.0, 0.0), (1.0, 1.0)), (0.0, 0.0, 0.0))
    """

    waypoints: Sequence[Sequence[float]]
    start: Sequence[float] = (0.0, 0.0, 0.0)
    reach_radius: float = 0.3
    max_steps: int = 300
    name: str = "custom"

    def __post_init__(self) -> None:
        waypoints = tuple((float(p[0]), float(p[1])) for p in self.waypoints)
        if not waypoints or any(len(p) != 2 for p in self.waypoints):
            raise ValueError(f"a mission needs at least one (x, y) waypoint, got {self.waypoints!r}")
        start = tuple(float(s) for s in self.start)
        if len(start) != 3:
            raise ValueError(f"start must be a pose (x, y, theta), got {self.start!r}")
        if not self.reach_radius > 0:
            raise ValueError(f"reach_radius must be positive, got {self.reach_radius}")
        if isinstance(self.max_steps, bool) or int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {self.max_steps!r}")
        object.__setattr__(self, "waypoints", waypoints)
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "reach_radius", float(self.reach_radius))
        object.__setattr__(self, "max_steps", int(self.max_steps))


MISSIONS: dict[str, Mission] = {
    # A 3 m square loop with 90-degree corners: about 12 m; a simple pursuit controller needs ~15 s
    # of the 30 s limit.
    "mission1": Mission(
        waypoints=((3.0, 0.0), (3.0, 3.0), (0.0, 3.0), (0.0, 0.0)),
        start=(0.0, 0.0, 0.0),
        reach_radius=0.3,
        max_steps=300,
        name="mission1",
    ),
    # A zigzag with hairpins (turns of ~110 to 180 degrees), a tighter reach radius and less time
    # to spare: about 25 m; the same controller needs ~35 s of the 45 s limit.
    "mission2": Mission(
        waypoints=((2.0, 1.5), (4.0, -1.5), (6.0, 1.5), (8.0, -1.5), (8.0, 1.5), (4.0, 0.0), (0.0, 1.0)),
        start=(0.0, 0.0, math.pi / 2),
        reach_radius=0.2,
        max_steps=450,
        name="mission2",
    ),
}


def random_mission(
    seed: int, *, waypoints: int, arena: float, min_gap: float, reach_radius: float = 0.3, max_steps: int = 300
) -> Mission:
    """A random mission: waypoints uniform in ``[-arena, arena]^2``, each at least ``min_gap`` from
    the previous one; the start at the origin with a uniform heading (so data covers every heading).

    Args:
        seed: seed of the mission's own generator (the same seed gives the same mission).

    Keyword Args:
        waypoints: how many waypoints.
        arena: half-width of the square the waypoints lie in, metres.
        min_gap: the least distance between consecutive waypoints (the first from the origin).
        reach_radius, max_steps: as in :class:`Mission`.

    Returns:
        the :class:`Mission`, named ``random<seed>``.

    Example:
        >>> mission = random_mission(0, waypoints=3, arena=2.0, min_gap=1.0)
        >>> len(mission.waypoints), mission.name, mission == random_mission(0, waypoints=3, arena=2.0, min_gap=1.0)
        (3, 'random0', True)
    """
    g = torch.Generator().manual_seed(seed)
    points, last = [], torch.zeros(2)
    while len(points) < waypoints:
        p = (torch.rand(2, generator=g) * 2 - 1) * arena
        if float((p - last).norm()) >= min_gap:
            points.append(tuple(p.tolist()))
            last = p
    heading = float((torch.rand((), generator=g) * 2 - 1) * math.pi)
    return Mission(points, start=(0.0, 0.0, heading), reach_radius=reach_radius, max_steps=max_steps,
                   name=f"random{seed}")


def next_waypoint(xy: torch.Tensor, waypoints: torch.Tensor, index: int, radius: float) -> int:
    """The active waypoint index after the robot reaches ``xy`` (reach rule shared by env and objective)."""
    while index < len(waypoints) and float(torch.linalg.vector_norm(xy - waypoints[index])) <= radius:
        index += 1
    return index


def resolve_mission(mission: str | Mission) -> Mission:
    if isinstance(mission, Mission):
        return mission
    if mission not in MISSIONS:
        raise ValueError(f"unknown mission {mission!r}; known: {sorted(MISSIONS)}")
    return MISSIONS[mission]
