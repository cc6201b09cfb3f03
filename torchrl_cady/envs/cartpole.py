"""Continuous cartpole: the gymnasium env and its batched torch physics.

The paper links mbrl-lib's ``cartpole_continuous``; we follow that code, not the paper's text.
The text says the action lies in ``[-3, 3]`` and orders the state ``[x, theta, x_dot, theta_dot]``;
the linked code (and this module) uses ``a in [-1, 1]`` (force ``10 * a``) and the state order
``[x, x_dot, theta, theta_dot]``. mbrl-lib's env itself no longer runs under gymnasium >= 1.0.

This module is the single source of truth for the task. :func:`cartpole_dynamics`,
:func:`cartpole_reward` and :func:`cartpole_termination` are batched torch functions that
planners use directly, and :class:`ContinuousCartPoleEnv` steps itself by calling the very same
functions, so no threshold or constant is written twice. :func:`cartpole_true_graph` gives the
ground-truth parents of the state deltas, as a mask indexed ``[input, output]``.

Reward: ``1.0`` for every step whose next state is still inside the thresholds, and ``0.0`` for
the step that terminates (mbrl-lib's torch ``reward_fns.cartpole`` does the same, while its env
pays ``1.0`` on that step too). A failed episode therefore returns one less than under mbrl-lib's
env; a 200-step success returns 200 under both. Scoring the fall as ``0`` keeps the reward
informative even for a planner that ignores termination.
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from .task import TaskSpec, UprightObjective

__all__ = [
    "CARTPOLE_ACTION_NAMES",
    "CARTPOLE_ENV_ID",
    "CARTPOLE_MAX_EPISODE_STEPS",
    "CARTPOLE_STATE_NAMES",
    "CARTPOLE_WEAK_EDGES",
    "ContinuousCartPoleEnv",
    "FORCE_MAG",
    "GRAVITY",
    "HALF_LENGTH",
    "MASS_CART",
    "MASS_POLE",
    "RESET_BOUND",
    "TAU",
    "THETA_THRESHOLD_RADIANS",
    "X_THRESHOLD",
    "cartpole_dynamics",
    "cartpole_reward",
    "cartpole_termination",
    "cartpole_true_graph",
    "CARTPOLE_TASK",
]

CARTPOLE_ENV_ID = "torchrl_cady/ContinuousCartPole-v0"
CARTPOLE_MAX_EPISODE_STEPS = 200

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_CART + MASS_POLE
HALF_LENGTH = 0.5
POLEMASS_LENGTH = MASS_POLE * HALF_LENGTH
FORCE_MAG = 10.0
TAU = 0.02
X_THRESHOLD = 2.4
THETA_THRESHOLD_RADIANS = 12 * 2 * math.pi / 360
RESET_BOUND = 0.05

CARTPOLE_STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")
CARTPOLE_ACTION_NAMES = ("force",)

# (input, output) indices into the [input, output] graph: theta_dot -> d x_dot and
# theta_dot -> d theta_dot. Both act only through theta_dot^2 sin(theta), so they are real but
# vanish at the upright pole and stay tiny near it; a structure learner may miss them.
CARTPOLE_WEAK_EDGES = ((3, 1), (3, 3))


def cartpole_dynamics(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """One explicit-Euler step of the cartpole, batched over any leading dimensions.

    The action is clipped to ``[-1, 1]`` (actuator saturation) so that the env and a planner
    agree even on out-of-range actions. The dtype of ``obs`` is kept.

    Args:
        obs: state ``[..., 4]`` ordered ``[x, x_dot, theta, theta_dot]``.
        action: ``[..., 1]`` in ``[-1, 1]``; the force on the cart is ``10 * action``.

    Returns:
        the next state ``[..., 4]``.

    Example:
        >>> next_obs = cartpole_dynamics(torch.zeros(3, 4), torch.ones(3, 1))
        >>> next_obs.shape
        torch.Size([3, 4])
        >>> next_obs[0, 1] > 0  # pushing right accelerates the cart to the right
        tensor(True)
    """
    x, x_dot, theta, theta_dot = obs.unbind(-1)
    force = FORCE_MAG * action[..., 0].clamp(-1.0, 1.0).to(obs.dtype)
    cos_theta = torch.cos(theta)
    sin_theta = torch.sin(theta)
    temp = (force + POLEMASS_LENGTH * theta_dot**2 * sin_theta) / TOTAL_MASS
    theta_acc = (GRAVITY * sin_theta - cos_theta * temp) / (
        HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos_theta**2 / TOTAL_MASS)
    )
    x_acc = temp - POLEMASS_LENGTH * theta_acc * cos_theta / TOTAL_MASS
    return torch.stack(
        (
            x + TAU * x_dot,
            x_dot + TAU * x_acc,
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc,
        ),
        dim=-1,
    )


def cartpole_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    """Whether a transition ends the episode, judged on ``next_obs``.

    Terminates when ``|x| > 2.4`` or ``|theta| > 12`` degrees, and also on a non-finite state,
    so that a diverging imagined trajectory counts as a failure rather than as alive.

    Args:
        obs: state before the step ``[..., 4]`` (unused; kept for the common signature).
        action: action ``[..., 1]`` (unused; kept for the common signature).
        next_obs: state after the step ``[..., 4]``.

    Returns:
        a bool tensor ``[...]``.

    Example:
        >>> next_obs = torch.tensor([[0.0, 0.0, 0.0, 0.0], [2.5, 0.0, 0.0, 0.0]])
        >>> cartpole_termination(None, None, next_obs)
        tensor([False,  True])
    """
    x = next_obs[..., 0]
    theta = next_obs[..., 2]
    out_of_bounds = (x.abs() > X_THRESHOLD) | (theta.abs() > THETA_THRESHOLD_RADIANS)
    return out_of_bounds | ~torch.isfinite(next_obs).all(dim=-1)


def cartpole_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    """Reward of a transition: ``1.0`` while ``next_obs`` is alive, ``0.0`` on termination.

    Args:
        obs: state before the step ``[..., 4]``.
        action: action ``[..., 1]``.
        next_obs: state after the step ``[..., 4]``.

    Returns:
        a float tensor ``[...]`` (the dtype of ``next_obs`` when it is floating point).

    Example:
        >>> next_obs = torch.tensor([[0.0, 0.0, 0.1, 0.0], [0.0, 0.0, 0.3, 0.0]])
        >>> cartpole_reward(None, None, next_obs)
        tensor([1., 0.])
    """
    dtype = next_obs.dtype if next_obs.is_floating_point() else torch.get_default_dtype()
    return (~cartpole_termination(obs, action, next_obs)).to(dtype)


def cartpole_true_graph() -> torch.Tensor:
    """Ground-truth parents of the state deltas, a bool mask ``[5, 4]`` indexed ``[input, output]``.

    Rows are the inputs ``x, x_dot, theta, theta_dot, force``; columns the deltas of
    ``x, x_dot, theta, theta_dot``. Eight of the twenty edges exist: ``dx <- x_dot``;
    ``d x_dot <- theta, theta_dot, force``; ``d theta <- theta_dot``;
    ``d theta_dot <- theta, theta_dot, force``. The two ``theta_dot -> velocity`` edges
    (:data:`CARTPOLE_WEAK_EDGES`) are real but tiny near upright.

    Returns:
        a bool tensor ``[5, 4]`` indexed ``[input, output]``.

    Example:
        >>> graph = cartpole_true_graph()
        >>> graph.shape, int(graph.sum())
        (torch.Size([5, 4]), 8)
        >>> bool(graph[1, 0])  # x_dot -> d x
        True
    """
    graph = torch.zeros(5, 4, dtype=torch.bool)
    graph[1, 0] = True
    graph[2, 1] = graph[3, 1] = graph[4, 1] = True
    graph[3, 2] = True
    graph[2, 3] = graph[3, 3] = graph[4, 3] = True
    return graph


class ContinuousCartPoleEnv(gymnasium.Env):
    """Continuous-action cartpole (mbrl-lib's physics) for gymnasium 1.x.

    Stepping calls :func:`cartpole_dynamics`, :func:`cartpole_reward` and
    :func:`cartpole_termination` on float32 tensors, so the env and any planner that uses
    them (through :data:`CARTPOLE_TASK`) agree to the bit. Episodes are not
    truncated here; ``gymnasium.make(CARTPOLE_ENV_ID)`` adds the 200-step limit.

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (a plain numpy drawing).

    Example:
        >>> env = ContinuousCartPoleEnv()
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, obs.dtype
        ((4,), dtype('float32'))
        >>> obs, reward, terminated, truncated, info = env.step(np.array([0.5], np.float32))
        >>> reward, terminated, truncated
        (1.0, False, False)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        # As in gymnasium's CartPole: twice the thresholds, so a terminating state is in bounds.
        high = np.array(
            [
                2 * X_THRESHOLD,
                np.finfo(np.float32).max,
                2 * THETA_THRESHOLD_RADIANS,
                np.finfo(np.float32).max,
            ],
            dtype=np.float32,
        )
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._state: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.np_random.uniform(-RESET_BOUND, RESET_BOUND, size=4).astype(np.float32)
        return self._state.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        obs = torch.from_numpy(self._state)
        act = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(1))
        next_obs = cartpole_dynamics(obs, act)
        reward = float(cartpole_reward(obs, act, next_obs))
        terminated = bool(cartpole_termination(obs, act, next_obs))
        self._state = next_obs.numpy()
        return self._state.copy(), reward, terminated, False, {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        height, width = 400, 600
        frame = np.full((height, width, 3), 255, dtype=np.uint8)
        state = self._state if self._state is not None else np.zeros(4, np.float32)
        scale = width / (4 * X_THRESHOLD)
        track_y = int(height * 0.75)
        frame[track_y, :] = 0
        cart_x = int(round(width / 2 + float(state[0]) * scale))
        cart_w, cart_h = 50, 30
        rows = slice(max(track_y - cart_h // 2, 0), min(track_y + cart_h // 2, height))
        cols = slice(max(cart_x - cart_w // 2, 0), min(cart_x + cart_w // 2, width))
        frame[rows, cols] = 0
        # Pole: every pixel within half the pole width of the segment from the pivot to its tip.
        pole_len = 2 * HALF_LENGTH * scale
        theta = float(state[2])
        start = np.array([cart_x, track_y - cart_h // 2], dtype=np.float64)
        end = start + pole_len * np.array([math.sin(theta), -math.cos(theta)])
        ys, xs = np.mgrid[0:height, 0:width]
        rel = np.stack((xs - start[0], ys - start[1]), axis=-1)
        seg = end - start
        t = np.clip(rel @ seg / (seg @ seg), 0.0, 1.0)
        dist = np.linalg.norm(rel - t[..., None] * seg, axis=-1)
        frame[dist <= 5.0] = (202, 152, 101)
        return frame


#: The cartpole as a task (:class:`~torchrl_cady.envs.TaskSpec`): the registry's ``"cartpole"``.
CARTPOLE_TASK = TaskSpec(
    name="cartpole", env_id=CARTPOLE_ENV_ID, state_names=CARTPOLE_STATE_NAMES, action_names=CARTPOLE_ACTION_NAMES,
    reward_fn=cartpole_reward, termination_fn=cartpole_termination, true_graph=cartpole_true_graph,
    weak_edges=CARTPOLE_WEAK_EDGES, preset="cartpole",
    objectives={"upright": UprightObjective(cartpole_reward, angle_index=2, max_angle=THETA_THRESHOLD_RADIANS)},
)
