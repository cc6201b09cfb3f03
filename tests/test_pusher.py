"""Pusher-v5: the torch reward reproduces the env's, the goal is constant, specs pass torchrl's checks."""
import inspect
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.mujoco.pusher_v5 import PusherEnv
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from gym_episodes import episode

from torchrl_cady.envs.pusher import (
    PUSHER_ACTION_NAMES,
    PUSHER_DYNAMIC_INDEX,
    PUSHER_DYNAMIC_STATE_NAMES,
    PUSHER_ENV_ID,
    PUSHER_GOAL_INDEX,
    PUSHER_MAX_EPISODE_STEPS,
    PUSHER_STATE_NAMES,
    pusher_reward,
    pusher_termination,
)


def zero_policy(env):
    return np.zeros(env.action_space.shape, np.float32)


def test_names_and_indices():
    assert len(PUSHER_STATE_NAMES) == 23 and len(set(PUSHER_STATE_NAMES)) == 23
    assert len(PUSHER_ACTION_NAMES) == 7
    assert PUSHER_DYNAMIC_INDEX == tuple(range(20)) and PUSHER_GOAL_INDEX == (20, 21, 22)
    assert PUSHER_DYNAMIC_STATE_NAMES == PUSHER_STATE_NAMES[:20]
    assert [PUSHER_STATE_NAMES[i] for i in PUSHER_GOAL_INDEX] == ["goal_x", "goal_y", "goal_z"]
    env = gymnasium.make(PUSHER_ENV_ID)
    assert env.observation_space.shape == (23,) and env.action_space.shape == (7,)
    assert np.all(env.action_space.low == -2.0) and np.all(env.action_space.high == 2.0)
    assert PUSHER_MAX_EPISODE_STEPS == env.spec.max_episode_steps == 100


def test_default_weights_are_the_envs():
    ours = inspect.signature(pusher_reward).parameters
    env_defaults = inspect.signature(PusherEnv.__init__).parameters
    for mine, theirs in (("near_weight", "reward_near_weight"), ("dist_weight", "reward_dist_weight"),
                         ("control_weight", "reward_control_weight")):
        assert ours[mine].default == env_defaults[theirs].default


def test_reward_matches_env_and_goal_is_constant():
    env = gymnasium.make(PUSHER_ENV_ID)
    obs, action, next_obs, rewards, *_ = episode(env, 0)
    assert obs.shape == (100, 23)
    ours = pusher_reward(obs, action, next_obs)
    assert ours.dtype == torch.float64
    assert (next_obs[:, 14:17] - obs[0, 14:17]).abs().max() > 0.1  # the fingertip moved: not a constant
    torch.testing.assert_close(ours, rewards, atol=1e-5, rtol=0.0)
    goal = torch.cat([obs[:, PUSHER_GOAL_INDEX], next_obs[:, PUSHER_GOAL_INDEX]])
    assert torch.equal(goal, goal[:1].expand_as(goal))
    assert torch.equal(next_obs[:-1], obs[1:])
    assert not pusher_termination(obs, action, next_obs).any()
    # Any leading batch shape.
    batched = pusher_reward(obs.view(10, 10, 23), action.view(10, 10, 7), next_obs.view(10, 10, 23))
    torch.testing.assert_close(batched.flatten(), ours)


def test_reward_matches_env_with_other_weights():
    weights = {"near_weight": 0.3, "dist_weight": 2.0, "control_weight": 0.05}
    env = gymnasium.make(PUSHER_ENV_ID, **{f"reward_{k}": v for k, v in weights.items()})
    obs, action, next_obs, rewards, *_ = episode(env, 1)
    torch.testing.assert_close(pusher_reward(obs, action, next_obs, **weights), rewards, atol=1e-5, rtol=0.0)


def test_zero_and_random_returns():
    env = gymnasium.make(PUSHER_ENV_ID)
    zero = [episode(env, seed, policy=zero_policy)[3].sum().item() for seed in range(5)]
    rand = [episode(env, seed)[3].sum().item() for seed in range(5)]
    print(f"Pusher-v5 returns, seeds 0-4: zero action {np.round(zero, 2)} (mean {np.mean(zero):.2f}); "
          f"random {np.round(rand, 2)} (mean {np.mean(rand):.2f})")
    # REFERENCE: about -54 with zero torques; random torques pay about 100 steps x 0.1 x 7 x 4/3 in control.
    assert -90.0 < zero[0] < -30.0 and -80.0 < np.mean(zero) < -40.0
    assert np.mean(rand) < np.mean(zero) - 40.0


def test_torchrl_env_specs_and_float32_reward():
    env = TransformedEnv(GymEnv(PUSHER_ENV_ID), DoubleToFloat())
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].dtype == torch.float32
    env.set_seed(0)
    td = env.rollout(20)
    assert td["observation"].shape == (20, 23) and td["observation"].dtype == torch.float32
    # On float32 observations the torch reward still matches the env's to float32 precision.
    ours = pusher_reward(td["observation"], td["action"], td["next", "observation"])
    torch.testing.assert_close(ours, td["next", "reward"].squeeze(-1), atol=1e-5, rtol=1e-5)


def test_reward_shape_errors():
    obs, action = torch.zeros(4, 23), torch.zeros(4, 7)
    with pytest.raises(ValueError, match="next_obs"):
        pusher_reward(obs, action, torch.zeros(4, 20))
    with pytest.raises(ValueError, match="action"):
        pusher_reward(obs, torch.zeros(4, 3), obs)


def test_simulator_model_steps_as_the_env_does():
    """benchmarks/pusher_ceiling.py's perfect model: a rollout from the live state gives, step by
    step, the observations env.step then reports for the same actions (to float32 rounding)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from pusher_ceiling import SimulatorModel

    env = gymnasium.make(PUSHER_ENV_ID)
    env.reset(seed=3)
    for _ in range(5):  # away from the start, so that the arm and the object have velocities
        obs, *_ = env.step(env.action_space.sample())
    model = SimulatorModel(env.unwrapped, threads=2)
    actions = torch.as_tensor(np.random.default_rng(0).uniform(-2, 2, (6, 4, 7)), dtype=torch.float32)  # [H, R, 7]
    start = torch.as_tensor(obs, dtype=torch.float32).expand(4, 23)
    try:
        predicted = model.rollout(start, actions)
        assert predicted.shape == (7, 4, 23) and torch.equal(predicted[0], start)
        assert torch.equal(model.predict(start[:1], actions[0, :1])[0], predicted[1, :1])
        assert not torch.equal(predicted[1:, 0], predicted[1:, 1])  # different actions, different paths
        truth = np.stack([env.step(actions[t, 2].double().numpy())[0] for t in range(6)])  # replay rollout 2
        assert np.abs(predicted[1:, 2].double().numpy() - truth).max() < 1e-5
        with pytest.raises(ValueError, match="current observation"):
            model.rollout(start, actions)  # the env has moved on: the start is stale
    finally:
        model.close()


@pytest.mark.parametrize("argv", [["--threads", "0"], ["--episodes", "-1"], ["--population", "1"], ["--steps", "0"]])
def test_pusher_ceiling_refuses_bad_counts(argv):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from pusher_ceiling import parse_args

    with pytest.raises(ValueError, match=f"^{argv[0]} must be an integer in"):
        parse_args(argv)


@pytest.mark.parametrize("value", ["1.0", "-0.1", "nan"])
def test_pusher_ceiling_refuses_a_noise_correlation_outside_0_1(value):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from pusher_ceiling import parse_args

    with pytest.raises(ValueError, match=r"^--noise-correlation must be"):
        parse_args(["--noise-correlation", value])
    assert parse_args(["--noise-correlation", "0.8"]).noise_correlation == 0.8


def test_pusher_runs_plans_refits_only_with_refit_with():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from pusher_runs import parse_args

    with pytest.raises(ValueError, match=r"^--plan-seeds plans with the refitted models of --refit-with or in --hand"):
        parse_args(["r", "--plan-seeds", "1000002"])
    with pytest.raises(ValueError, match=r"^--handover hands episodes between the runs' f\^D"):
        parse_args(["r", "--handover", "30"])  # no seeds to start from
    with pytest.raises(ValueError, match=r"^--handover must be an integer in"):
        parse_args(["r", "--plan-seeds", "3", "--handover", "-1"])
    assert parse_args(["r", "--plan-seeds", "3", "--handover", "30", "60"]).handover == [30, 60]
    with pytest.raises(SystemExit):
        parse_args(["--refit-with", "a.pt", "b.pt"])  # no run to refit: refused, not ignored
    with pytest.raises(ValueError, match=r"^--plan-seeds must be an integer in"):
        parse_args(["r", "--refit-with", "a.pt", "b.pt", "--plan-seeds", "-1"])
    assert parse_args(["r", "--refit-with", "a.pt", "b.pt", "--plan-seeds", "3", "4"]).plan_seeds == [3, 4]
