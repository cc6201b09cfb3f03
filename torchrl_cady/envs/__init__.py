"""Environments with their batched torch reward, termination and ground-truth graphs.

Importing this package registers ``torchrl_cady/ContinuousCartPole-v0`` (200-step limit) with
gymnasium; importing it again is harmless.
"""
import gymnasium

from torchrl_cady.envs.cartpole import (
    CARTPOLE_ACTION_NAMES,
    CARTPOLE_ENV_ID,
    CARTPOLE_MAX_EPISODE_STEPS,
    CARTPOLE_STATE_NAMES,
    CARTPOLE_WEAK_EDGES,
    THETA_THRESHOLD_RADIANS,
    X_THRESHOLD,
    ContinuousCartPoleEnv,
    cartpole_dynamics,
    cartpole_reward,
    cartpole_termination,
    cartpole_true_graph,
)

__all__ = [
    "CARTPOLE_ACTION_NAMES",
    "CARTPOLE_ENV_ID",
    "CARTPOLE_MAX_EPISODE_STEPS",
    "CARTPOLE_STATE_NAMES",
    "CARTPOLE_WEAK_EDGES",
    "THETA_THRESHOLD_RADIANS",
    "X_THRESHOLD",
    "ContinuousCartPoleEnv",
    "cartpole_dynamics",
    "cartpole_reward",
    "cartpole_termination",
    "cartpole_true_graph",
]


def _register_envs() -> None:
    if CARTPOLE_ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=CARTPOLE_ENV_ID,
            entry_point="torchrl_cady.envs.cartpole:ContinuousCartPoleEnv",
            max_episode_steps=CARTPOLE_MAX_EPISODE_STEPS,
        )


_register_envs()
