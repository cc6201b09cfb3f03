"""A top-down drawing of a mission and a path (matplotlib's object API: no pyplot, no global backend)."""
from __future__ import annotations

import math

import numpy as np

from .missions import Mission

__all__ = ["mission_figure"]


def mission_figure(trajectory_xy, mission: Mission, *, pose=None, title: str | None = None, size=(6.0, 6.0), dpi=100):
    """A matplotlib Figure (no pyplot, no global backend) with the mission and a path.

    Args:
        trajectory_xy: positions ``[T, 2]`` (numpy-like; ``T`` may be 0).
        mission: the :class:`~torchrl_cady.envs.diff_drive.Mission`: start, numbered waypoints
            and their reach circles.

    Keyword Args:
        pose: the robot's pose ``(x, y, theta)`` to mark, or None.
        title: default the mission's name.
        size, dpi: the figure's size in inches and resolution.

    Returns:
        a ``matplotlib.figure.Figure``.

    Example:
        >>> from torchrl_cady.envs.diff_drive import MISSIONS
        >>> figure = mission_figure([[0.0, 0.0], [1.0, 0.5]], MISSIONS["mission1"])
        >>> figure.axes[0].get_title()
        'mission1'
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    figure = Figure(figsize=size, dpi=dpi)
    ax = figure.add_subplot()
    waypoints = np.asarray(mission.waypoints)
    ax.plot(waypoints[:, 0], waypoints[:, 1], ":", color="0.6", lw=1)
    for i, (wx, wy) in enumerate(waypoints):
        ax.add_patch(Circle((wx, wy), mission.reach_radius, color="tab:orange", alpha=0.3))
        ax.annotate(str(i + 1), (wx, wy), ha="center", va="center", fontsize=8)
    sx, sy, stheta = mission.start
    ax.annotate("", (sx + 0.5 * math.cos(stheta), sy + 0.5 * math.sin(stheta)), (sx, sy),
                arrowprops=dict(arrowstyle="->", color="tab:green"))
    ax.plot([sx], [sy], "o", color="tab:green", label="start")
    path = np.asarray(trajectory_xy, dtype=np.float64).reshape(-1, 2)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], "-", color="tab:blue", lw=1.5, label="path")
    if pose is not None:
        ax.plot([pose[0]], [pose[1]], "s", color="tab:blue")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title if title is not None else mission.name)
    ax.legend(loc="best", fontsize=8)
    return figure
