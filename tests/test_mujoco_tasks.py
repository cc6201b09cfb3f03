"""InvertedPendulum-v5 and Reacher-v5: the torch reward and termination equal the env's, step by step."""
import gymnasium
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gym_episodes import episode

from torchrl_cady.envs import INVERTED_PENDULUM_TASK, REACHER_TASK, get_task
from torchrl_cady.envs.inverted_pendulum import (
    inverted_pendulum_reward,
    inverted_pendulum_termination,
    inverted_pendulum_true_graph,
)
from torchrl_cady.envs.reacher import reacher_reward


def test_inverted_pendulum_reward_and_termination_match_the_env():
    for seed in range(4):
        obs, action, next_obs, reward, terminated, _ = episode("InvertedPendulum-v5", seed)
        assert terminated[-1] == 1.0  # random actions drop the pole well within 1000 steps
        torch.testing.assert_close(inverted_pendulum_reward(obs, action, next_obs), reward, atol=0.0, rtol=0.0)
        assert torch.equal(inverted_pendulum_termination(obs, action, next_obs), terminated.bool())


def test_inverted_pendulum_true_graph_is_the_step_jacobians_support():
    """Finite differences of the env's step at random states: every input but x moves every delta."""
    env = gymnasium.make("InvertedPendulum-v5").unwrapped
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    jacobians = []
    for _ in range(20):
        state = np.concatenate([rng.uniform(-0.3, 0.3, 1), rng.uniform(-0.15, 0.15, 1), rng.uniform(-1, 1, 2)])
        action = rng.uniform(-3, 3, 1)

        def step(x, u):
            env.set_state(x[:2], x[2:])
            return env.step(u)[0] - x

        inputs = np.concatenate([state, action])
        rows = []
        for i in range(5):
            d = np.zeros(5)
            d[i] = 1e-5
            plus, minus = inputs + d, inputs - d
            rows.append((step(plus[:4], plus[4:]) - step(minus[:4], minus[4:])) / 2e-5)
        jacobians.append(np.abs(np.array(rows)))
    support = torch.as_tensor(np.median(jacobians, 0) > 1e-6)
    assert torch.equal(support, inverted_pendulum_true_graph())


def test_reacher_reward_matches_the_env_and_the_target_is_constant():
    for seed in range(3):
        obs, action, next_obs, reward, terminated, _ = episode("Reacher-v5", seed)
        assert len(reward) == 50 and not terminated.any()
        # the env squares the float32 action in float32: agreement to float32 precision
        torch.testing.assert_close(reacher_reward(obs, action, next_obs), reward, atol=1e-6, rtol=0.0)
        target = next_obs[:, 4:6]
        assert torch.equal(target, target[:1].expand_as(target)) and torch.equal(obs[0, 4:6], target[0])
    weights = {"dist_weight": 0.5, "control_weight": 2.0}
    obs, action, next_obs, reward, *_ = episode("Reacher-v5", 7, reward_dist_weight=0.5, reward_control_weight=2.0)
    torch.testing.assert_close(reacher_reward(obs, action, next_obs, **weights), reward, atol=1e-6, rtol=0.0)


@pytest.mark.parametrize("task", [INVERTED_PENDULUM_TASK, REACHER_TASK], ids=lambda t: t.name)
def test_task_env_passes_torchrl_checks_and_scores_like_the_env(task):
    assert get_task(task.name) is task and task.preset is None
    env = task.make_env(seed=0)
    check_env_specs(env, seed=0)
    data = env.rollout(30)
    assert data["observation"].dtype == torch.float32
    obs, action, next_obs = data["observation"], data["action"], data["next", "observation"]
    torch.testing.assert_close(task.reward_fn(obs, action, next_obs), data["next", "reward"].squeeze(-1), atol=1e-5, rtol=1e-5)
    if task.termination_fn is not None:
        assert torch.equal(task.termination_fn(obs, action, next_obs), data["next", "terminated"].squeeze(-1))
    if task.truth() is not None:
        assert task.identifiable_edges().sum() == task.truth().numel() - len(task.weak_edges)
