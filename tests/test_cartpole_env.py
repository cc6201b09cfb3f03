"""Contract and exact-answer tests for the continuous cartpole env and its torch functions."""
import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import torchrl_cady.envs as envs
from torchrl_cady.envs import CARTPOLE_TASK, TaskSpec, UprightObjective
from torchrl_cady.envs.cartpole import (
    CARTPOLE_ENV_ID,
    CARTPOLE_WEAK_EDGES,
    THETA_THRESHOLD_RADIANS,
    X_THRESHOLD,
    ContinuousCartPoleEnv,
    cartpole_dynamics,
    cartpole_reward,
    cartpole_termination,
    cartpole_true_graph,
)


def _numpy_step(state, a):
    """Independent float64 re-derivation of mbrl-lib's continuous cartpole step."""
    g, m_c, m_p, l, tau = 9.8, 1.0, 0.1, 0.5, 0.02
    x, x_dot, theta, theta_dot = (float(v) for v in state)
    force = 10.0 * float(a)
    total = m_c + m_p
    temp = (force + m_p * l * theta_dot**2 * math.sin(theta)) / total
    theta_acc = (g * math.sin(theta) - math.cos(theta) * temp) / (
        l * (4.0 / 3.0 - m_p * math.cos(theta) ** 2 / total)
    )
    x_acc = temp - m_p * l * theta_acc * math.cos(theta) / total
    return np.array(
        [x + tau * x_dot, x_dot + tau * x_acc, theta + tau * theta_dot, theta_dot + tau * theta_acc]
    )


def _pd_policy(obs):
    return np.clip([10.0 * obs[2] + 1.0 * obs[3]], -1.0, 1.0).astype(np.float32)


def test_gymnasium_check_env():
    # Through make, so the unwrapped env has a spec and the checker also tries its render modes.
    check_env(gymnasium.make(CARTPOLE_ENV_ID).unwrapped)
    check_env(gymnasium.make(CARTPOLE_ENV_ID, render_mode="rgb_array").unwrapped)


def test_spaces_and_reset():
    env = ContinuousCartPoleEnv()
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.shape == (4,)
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and np.all(np.abs(obs) <= 0.05)
    assert np.array_equal(obs, env.reset(seed=3)[0])


def test_registration_is_idempotent_and_truncates_at_200():
    envs._register_envs()
    env = gymnasium.make(CARTPOLE_ENV_ID)
    assert env.spec.max_episode_steps == 200
    obs, _ = env.reset(seed=0)
    total, steps = 0.0, 0
    while True:
        obs, reward, terminated, truncated, _ = env.step(_pd_policy(obs))
        total += reward
        steps += 1
        if terminated or truncated:
            break
    assert (steps, total, terminated, truncated) == (200, 200.0, False, True)


def test_torchrl_check_env_specs():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(CARTPOLE_ENV_ID)
    env.set_seed(0)
    check_env_specs(env)


def test_one_step_matches_hand_derivation():
    state = np.array([0.1, -0.2, 0.05, 0.3])
    action = 0.7
    expected = _numpy_step(state, action)

    out64 = cartpole_dynamics(torch.tensor(state), torch.tensor([action], dtype=torch.float64))
    assert out64.dtype == torch.float64
    np.testing.assert_allclose(out64.numpy(), expected, rtol=0, atol=1e-12)

    env = ContinuousCartPoleEnv()
    env.reset(seed=0)
    env._state = state.astype(np.float32)
    obs, reward, terminated, truncated, _ = env.step(np.array([action], np.float32))
    np.testing.assert_allclose(obs, expected, rtol=0, atol=1e-6)
    assert (reward, terminated, truncated) == (1.0, False, False)


def test_env_step_equals_torch_functions_exactly():
    env = ContinuousCartPoleEnv()
    obs, _ = env.reset(seed=1)
    action = np.array([-0.3], np.float32)
    next_obs, reward, terminated, _, _ = env.step(action)
    t_obs, t_act = torch.from_numpy(obs), torch.from_numpy(action)
    t_next = cartpole_dynamics(t_obs, t_act)
    assert np.array_equal(next_obs, t_next.numpy())
    assert reward == float(cartpole_reward(t_obs, t_act, t_next))
    assert terminated == bool(cartpole_termination(t_obs, t_act, t_next))


def test_action_is_clipped():
    obs = torch.tensor([0.0, 0.1, 0.02, -0.1])
    assert torch.equal(
        cartpole_dynamics(obs, torch.tensor([5.0])), cartpole_dynamics(obs, torch.tensor([1.0]))
    )


def test_batched_matches_per_sample():
    gen = torch.Generator().manual_seed(0)
    obs = (torch.rand(3, 5, 4, generator=gen) - 0.5) * torch.tensor([4.0, 2.0, 0.4, 2.0])
    action = torch.rand(3, 5, 1, generator=gen) * 2 - 1
    batched = cartpole_dynamics(obs, action)
    assert batched.shape == (3, 5, 4)
    assert cartpole_reward(obs, action, batched).shape == (3, 5)
    assert cartpole_termination(obs, action, batched).dtype == torch.bool
    for i in range(3):
        for j in range(5):
            single = cartpole_dynamics(obs[i, j], action[i, j])
            torch.testing.assert_close(batched[i, j], single, rtol=0, atol=1e-7)
            np.testing.assert_allclose(
                single.numpy(), _numpy_step(obs[i, j], action[i, j]), rtol=0, atol=1e-5
            )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_termination_at_thresholds(dtype):
    eps = 1e-4
    rows = [
        ([0.0, 0.0, 0.0, 0.0], False),
        ([X_THRESHOLD, 0.0, 0.0, 0.0], False),
        ([-X_THRESHOLD, 0.0, 0.0, 0.0], False),
        ([X_THRESHOLD + eps, 0.0, 0.0, 0.0], True),
        ([-X_THRESHOLD - eps, 0.0, 0.0, 0.0], True),
        ([0.0, 0.0, THETA_THRESHOLD_RADIANS - eps, 0.0], False),
        ([0.0, 0.0, -THETA_THRESHOLD_RADIANS + eps, 0.0], False),
        ([0.0, 0.0, THETA_THRESHOLD_RADIANS + eps, 0.0], True),
        ([0.0, 0.0, -THETA_THRESHOLD_RADIANS - eps, 0.0], True),
        ([0.0, 100.0, 0.0, -100.0], False),  # velocities never terminate
        ([0.0, float("nan"), 0.0, 0.0], True),  # a diverged state is a failure
        ([0.0, 0.0, 0.0, float("inf")], True),
    ]
    next_obs = torch.tensor([r[0] for r in rows], dtype=dtype)
    expected = torch.tensor([r[1] for r in rows])
    obs, action = torch.zeros_like(next_obs), torch.zeros(len(rows), 1, dtype=dtype)
    assert torch.equal(cartpole_termination(obs, action, next_obs), expected)
    reward = cartpole_reward(obs, action, next_obs)
    assert reward.dtype == dtype
    assert torch.equal(reward, (~expected).to(dtype))
    assert math.isclose(THETA_THRESHOLD_RADIANS, math.radians(12.0))


def test_env_terminates_with_zero_reward():
    env = ContinuousCartPoleEnv()
    env.reset(seed=0)
    env._state = np.array([0.0, 0.0, THETA_THRESHOLD_RADIANS - 1e-3, 1.0], np.float32)
    _, reward, terminated, truncated, _ = env.step(np.array([0.0], np.float32))
    assert (reward, terminated, truncated) == (0.0, True, False)


def test_true_graph_matches_jacobian_sparsity():
    graph = cartpole_true_graph()
    assert graph.shape == (5, 4) and graph.dtype == torch.bool
    assert int(graph.sum()) == 8
    assert CARTPOLE_TASK.truth().equal(graph) and CARTPOLE_TASK.weak_edges == CARTPOLE_WEAK_EDGES
    for i, j in CARTPOLE_WEAK_EDGES:
        assert graph[i, j] and i == 3

    def delta(inputs):
        obs, action = inputs[:4], inputs[4:]
        return cartpole_dynamics(obs, action) - obs

    point = torch.tensor([0.3, -0.4, 0.1, 0.5, 0.6], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(delta, point)  # [output, input]
    assert torch.equal(jac.T.abs() > 1e-9, graph)

    # The weak edges shrink to nothing as the pole comes upright and stops rotating.
    upright = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.6], dtype=torch.float64)
    jac0 = torch.autograd.functional.jacobian(delta, upright).T
    for i, j in CARTPOLE_WEAK_EDGES:
        assert jac0[i, j].abs() < 1e-12


def test_task_spec_names_the_env_functions():
    assert CARTPOLE_TASK.reward_fn is cartpole_reward
    assert CARTPOLE_TASK.termination_fn is cartpole_termination
    assert CARTPOLE_TASK.state_names == ("x", "x_dot", "theta", "theta_dot")
    assert CARTPOLE_TASK.action_names == ("force",)


def test_named_objectives_and_a_clear_error_for_an_unknown_one():
    assert CARTPOLE_TASK.objective("reward") is cartpole_reward and CARTPOLE_TASK.objective(None) is cartpole_reward
    upright = CARTPOLE_TASK.objective("upright")
    states = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, 0.5, -0.2, 0.3], [0.0, 0.0, 0.25, 0.0], [2.5, 0.0, 0.0, 0.0]])
    ratio = states[:, 2] / THETA_THRESHOLD_RADIANS
    expected = cartpole_reward(None, None, states) * (1 - 0.1 * ratio**2)
    assert torch.equal(upright(None, None, states), expected)
    assert upright(None, None, states)[2:].eq(0).all()  # terminal steps are worth nothing either way
    with pytest.raises(ValueError, match=r"no planning objective 'tall'; choose 'reward' .* \['upright'\]"):
        CARTPOLE_TASK.objective("tall")
    with pytest.raises(ValueError, match="not named 'reward'"):
        TaskSpec("toy", CARTPOLE_ENV_ID, ("x",), ("u",), objectives={"reward": cartpole_reward})
    with pytest.raises(ValueError, match=r"weight must be a finite number in \[0.0, 1.0\), got 1.0"):
        UprightObjective(cartpole_reward, angle_index=2, max_angle=0.2, weight=1.0)
    with pytest.raises(TypeError, match=r"objective 'upright' must be callable, got str"):
        TaskSpec("toy", CARTPOLE_ENV_ID, ("x",), ("u",), objectives={"upright": "upright"})


def test_steady_objective_penalises_each_term_up_to_its_scale_and_survival_always_wins():
    from torchrl_cady.envs import INVERTED_PENDULUM_TASK, SteadyObjective

    steady = INVERTED_PENDULUM_TASK.objective("steady")  # angle 0.2 rad x 0.1, cart speed 1 m/s x 0.5, x 1 m x 0.1
    states = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.5, 0.1, 0.5, 0.0], [0.99, 0.0, 4.0, 0.0], [0.0, 0.25, 0.0, 0.0]])
    expected = torch.tensor([1.0, 1 - 0.1 * 0.25 - 0.5 * 0.25 - 0.1 * 0.25, 1 - 0.5 - 0.1 * 0.99**2, 0.0])
    torch.testing.assert_close(steady(None, None, states), expected)  # the speed saturates; a fall is worth 0
    assert float(steady(None, None, states[2:3])) > 1 - 0.7  # the worst alive step still beats any fall
    with pytest.raises(ValueError, match="weights must sum to less than 1 .* got 1"):
        SteadyObjective(cartpole_reward, ((2, 0.2, 0.5), (1, 1.0, 0.5)))
    with pytest.raises(ValueError, match=r"scale must be a finite number in \(0.0, inf., got 0.0"):
        SteadyObjective(cartpole_reward, ((2, 0.0, 0.1),))
    with pytest.raises(ValueError, match="one or more .index, scale, weight. triples"):
        SteadyObjective(cartpole_reward, ())
    with pytest.raises(ValueError, match=r"one or more .index, scale, weight. triples, got \(2, 0.2, 0.1\)"):
        SteadyObjective(cartpole_reward, (2, 0.2, 0.1))  # one triple without its outer tuple
    with pytest.raises(TypeError, match="reward_fn must be callable"):
        SteadyObjective(None, ((2, 0.2, 0.1),))


def test_render_rgb_array():
    env = ContinuousCartPoleEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert (frame != 255).any()
    assert ContinuousCartPoleEnv().render() is None


def test_random_policy_return_band():
    env = gymnasium.make(CARTPOLE_ENV_ID)
    env.action_space.seed(0)
    returns = []
    for seed in range(20):
        env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += reward
            done = terminated or truncated
        returns.append(total)
    assert 15.0 <= np.mean(returns) <= 40.0
