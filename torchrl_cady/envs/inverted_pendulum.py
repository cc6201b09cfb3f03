"""InvertedPendulum: gymnasium's ``InvertedPendulum-v5`` (MuJoCo) with its reward and termination in torch.

The observation is ``qpos`` then ``qvel``: the cart position ``x``, the pole angle ``theta``, and
their velocities; the action is the cart force in ``[-3, 3]`` (gear 100). A step lasts 0.04 s
(two RK4 steps of 0.02 s); an episode ends when ``|theta| > 0.2`` after a step or after 1000 steps.
The reward is 1 for every step that does not terminate, so a perfect episode returns 1000.
Observations arrive as float64 (``TaskSpec(float64=True)`` casts them).
"""
from __future__ import annotations

import gymnasium
import torch

from .task import SteadyObjective, TaskSpec, UprightObjective

__all__ = [
    "INVERTED_PENDULUM_ENV_ID",
    "INVERTED_PENDULUM_MAX_ANGLE",
    "INVERTED_PENDULUM_STATE_NAMES",
    "INVERTED_PENDULUM_TASK",
    "inverted_pendulum_reward",
    "inverted_pendulum_termination",
    "inverted_pendulum_true_graph",
]

INVERTED_PENDULUM_ENV_ID = "InvertedPendulum-v5"
INVERTED_PENDULUM_STATE_NAMES: tuple[str, ...] = ("x", "theta", "x_dot", "theta_dot")
#: ``|theta|`` beyond which the env terminates (radians); ``InvertedPendulumEnv.step`` hard-codes it.
INVERTED_PENDULUM_MAX_ANGLE = 0.2
INVERTED_PENDULUM_MAX_EPISODE_STEPS: int = gymnasium.spec(INVERTED_PENDULUM_ENV_ID).max_episode_steps


def inverted_pendulum_termination(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The env's termination: ``|theta| > 0.2`` after the step, or a non-finite ``next_obs``.

    Args:
        obs, action, next_obs: a batch of transitions ``[..., dim]`` (only those the function reads
            need be given).

    Returns:
        a bool tensor ``[...]``.

    Example:
        >>> next_obs = torch.tensor([[0.0, 0.1, 0.0, 0.0], [0.0, -0.3, 0.0, 0.0]])
        >>> inverted_pendulum_termination(None, None, next_obs)
        tensor([False,  True])
    """
    return ~torch.isfinite(next_obs).all(-1) | (next_obs[..., 1].abs() > INVERTED_PENDULUM_MAX_ANGLE)


def inverted_pendulum_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The env's reward: 1 for a step that does not terminate, else 0, in ``next_obs``'s dtype.

    Args:
        obs, action, next_obs: a batch of transitions ``[..., dim]`` (only those the function reads
            need be given).

    Returns:
        the reward ``[...]``.

    Example:
        >>> inverted_pendulum_reward(None, None, torch.tensor([[0.0, 0.1, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0]]))
        tensor([1., 0.])
    """
    return (~inverted_pendulum_termination(obs, action, next_obs)).to(next_obs.dtype)


def inverted_pendulum_true_graph() -> torch.Tensor:
    """Parents of the state deltas ``[5, 4]`` (``[input, output]``): every input but ``x`` reaches every delta.

    The step is two RK4 steps, so the angle, both velocities and the force reach every delta
    within one step (measured by finite differences of the env's step: ``tests/test_mujoco_tasks.py``);
    the cart position reaches none (the dynamics are translation invariant away from the rail's
    ends at ``|x| = 1``). 16 of 20 edges; the two weakest (``x_dot -> d theta``, ``theta_dot -> d x``,
    about 1e-4 per unit) are :data:`INVERTED_PENDULUM_TASK`'s ``weak_edges``.

    Returns:
        a bool tensor ``[5, 4]`` indexed ``[input, output]``.

    Example:
        >>> inverted_pendulum_true_graph().sum(0).tolist()
        [4, 4, 4, 4]
    """
    graph = torch.ones(5, 4, dtype=torch.bool)
    graph[0] = False
    return graph


#: InvertedPendulum-v5 as a task: all four states modelled; no preset (the class defaults).
INVERTED_PENDULUM_TASK = TaskSpec(
    name="inverted_pendulum", env_id=INVERTED_PENDULUM_ENV_ID, state_names=INVERTED_PENDULUM_STATE_NAMES,
    action_names=("force",), reward_fn=inverted_pendulum_reward, termination_fn=inverted_pendulum_termination,
    float64=True, true_graph=inverted_pendulum_true_graph, weak_edges=((2, 1), (3, 0)),
    objectives={
        "upright": UprightObjective(inverted_pendulum_reward, angle_index=1, max_angle=INVERTED_PENDULUM_MAX_ANGLE),
        # also the cart: still (x_dot, saturating at 1 m/s) and away from the slider's ends (|x| = 1)
        "steady": SteadyObjective(inverted_pendulum_reward,
                                  ((1, INVERTED_PENDULUM_MAX_ANGLE, 0.1), (2, 1.0, 0.5), (0, 1.0, 0.1))),
    },
)
