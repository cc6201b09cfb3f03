"""PointMaze: gymnasium-robotics' ``PointMaze_UMazeDense-v3``, a goal-conditioned navigation task.

A force-actuated ball (radius 0.1) moves in a U-shaped maze of unit cells. The env's observation
is a dict; the flat observation here is ``observation`` (``x, y, vx, vy``) then ``desired_goal``
(``goal_x, goal_y``). The point mass is modelled, the goal is passed through: with the env's
defaults (``continuing_task=True``, ``reset_target=False``) the goal never moves within an
episode and the episode never terminates; it lasts 300 steps of 0.01 s. Actions are forces in
``[-1, 1]^2`` (gear 100); the env clips the velocity to ``[-5, 5]`` before each step.

The dense reward is ``exp(-||(x, y) - goal||)`` after the step; ``info["success"]`` says the ball
is within 0.45 of the goal. :func:`point_maze_reward` reproduces the reward.

The free-space graph (:func:`point_mass_true_graph`) holds only where the ball touches no wall:
:func:`away_from_walls` selects those transitions, and the AUROC against this graph is scored on a
structure estimated from them alone (``TaskSpec.truth_holds``).
"""
from __future__ import annotations

from functools import partial

import torch

from .robotics import make_robotics_env
from .task import TaskSpec

__all__ = [
    "POINT_MAZE_ENV_ID",
    "POINT_MAZE_OBSERVATION_NAMES",
    "POINT_MAZE_STATE_NAMES",
    "POINT_MAZE_TASK",
    "U_MAZE",
    "away_from_walls",
    "point_maze_reward",
    "point_mass_true_graph",
]

POINT_MAZE_ENV_ID = "PointMaze_UMazeDense-v3"
POINT_MAZE_STATE_NAMES: tuple[str, ...] = ("x", "y", "vx", "vy")
POINT_MAZE_OBSERVATION_NAMES: tuple[str, ...] = (*POINT_MAZE_STATE_NAMES, "goal_x", "goal_y")
#: The env's map (gymnasium_robotics.envs.maze.maps.U_MAZE): 1 is a wall cell, rows from the top.
U_MAZE: tuple[tuple[int, ...], ...] = (
    (1, 1, 1, 1, 1),
    (1, 0, 0, 0, 1),
    (1, 1, 1, 0, 1),
    (1, 0, 0, 0, 1),
    (1, 1, 1, 1, 1),
)
#: The env's success radius (``info["success"]``).
POINT_MAZE_SUCCESS_DISTANCE = 0.45
_BALL_RADIUS = 0.1


def point_maze_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The dense reward ``exp(-||(x, y) - goal||)`` of ``next_obs`` ``[..., 6]``, batched.

    Args:
        obs, action, next_obs: a batch of transitions ``[..., dim]`` (only those the function reads
            need be given).

    Returns:
        the reward ``[...]``.

    Example:
        >>> point_maze_reward(None, None, torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]]))
        tensor([1.0000, 0.3679])
    """
    return torch.exp(-torch.linalg.vector_norm(next_obs[..., 0:2] - next_obs[..., 4:6], dim=-1))


def point_mass_true_graph() -> torch.Tensor:
    """The point mass's graph in free space, ``[6, 4]`` (``[input, output]``; inputs ``x, y, vx, vy, ax, ay``).

    Semi-implicit Euler with joint damping: ``d v <- v (damping), a``; ``d x <- v, a`` (the
    position moves by the new velocity), per axis, and nothing across axes. 8 of 24 edges; the
    damping edges ``v -> d v`` (0.0024 per unit velocity against 0.24 per unit force, measured by
    finite differences of the env's step) are the task's ``weak_edges``.

    Returns:
        a bool tensor ``[6, 4]`` indexed ``[input, output]``.

    Example:
        >>> point_mass_true_graph().int().tolist()
        [[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1]]
    """
    graph = torch.zeros(6, 4, dtype=torch.bool)
    for axis in (0, 1):
        for source in (2 + axis, 4 + axis):  # velocity and force of this axis
            graph[source, axis] = graph[source, 2 + axis] = True
    return graph


def _wall_centres(maze_map=U_MAZE, scaling: float = 1.0) -> torch.Tensor:
    """Centres ``[W, 2]`` of the wall cells, in the env's coordinates (the map centred on 0)."""
    rows, cols = len(maze_map), len(maze_map[0])
    x_centre, y_centre = cols / 2 * scaling, rows / 2 * scaling
    return torch.tensor([((j + 0.5) * scaling - x_centre, y_centre - (i + 0.5) * scaling)
                         for i in range(rows) for j in range(cols) if maze_map[i][j] == 1])


def away_from_walls(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, *, clearance: float = 0.1) -> torch.Tensor:
    """Transitions ``[...]`` in which the ball is more than ``clearance`` from every wall, before and after.

    Contact adds edges the free-space graph lacks (a wall stops a velocity depending on the
    position); a step moves the ball by at most 0.05 (velocity clipped to 5, 0.01 s).

    Args:
        obs, action, next_obs: a batch of transitions ``[..., 6]`` (``action`` is not read).

    Keyword Args:
        clearance: the least distance from every wall, before and after the step.

    Returns:
        a bool tensor ``[...]``.

    Example:
        >>> obs = torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.35, 0.0, 0.0, 0.0, 0.0]])
        >>> away_from_walls(obs, None, obs).tolist()  # a corridor centre, then 0.05 from the top wall
        [True, False]
    """
    walls = _wall_centres().to(obs)

    def clear(o):
        gap = ((o[..., None, 0:2] - walls).abs() - 0.5).clamp_min(0.0)  # per-axis distance to each wall square
        return torch.linalg.vector_norm(gap, dim=-1).amin(-1) > _BALL_RADIUS + clearance

    return clear(obs) & clear(next_obs)


#: PointMaze UMaze (dense) as a task: the point mass modelled, the goal passed through; no preset.
POINT_MAZE_TASK = TaskSpec(
    name="point_maze", env_id=None, make_base_env=partial(make_robotics_env, POINT_MAZE_ENV_ID),
    state_names=POINT_MAZE_STATE_NAMES, action_names=("ax", "ay"), reward_fn=point_maze_reward, float64=True,
    observation_keys=("observation", "desired_goal"), observation_names=POINT_MAZE_OBSERVATION_NAMES,
    true_graph=point_mass_true_graph, weak_edges=((2, 2), (3, 3)), truth_holds=away_from_walls,
    success_key="success",
)
