"""Episodes of gymnasium envs as float64 tensors, for the tests that compare our torch rewards,
terminations and success flags with the env's own, step by step."""
import gymnasium
import numpy as np
import torch


def random_action(env):
    return env.action_space.sample()


def episode(env, seed, *, policy=random_action, steps=None, flatten=np.asarray, **make_kwargs):
    """One episode (or its first ``steps`` steps) from ``reset(seed=seed)``, the action space seeded too.

    ``env`` is an env or an env id (made with ``make_kwargs``); ``policy(env)`` picks each action;
    ``flatten`` turns a dict observation into one array. Returns float64 tensors ``obs, action,
    next_obs, reward, terminated, success`` stacked over the steps; ``success`` is the info's
    ``"success"`` or ``"is_success"`` flag, NaN where the env reports neither.
    """
    env = gymnasium.make(env, **make_kwargs) if isinstance(env, str) else env
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = []
    while True:
        action = policy(env)
        next_obs, reward, terminated, truncated, info = env.step(action)
        success = info.get("success", info.get("is_success", np.nan))
        out.append((flatten(obs), action, flatten(next_obs), reward, terminated, float(success)))
        obs = next_obs
        if terminated or truncated or (steps is not None and len(out) >= steps):
            break
    return tuple(torch.as_tensor(np.stack(x), dtype=torch.float64) for x in zip(*out))
