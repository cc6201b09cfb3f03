"""PointMaze UMaze (dense) and FetchReach (dense): rewards and success equal the env's, step by
step; the free-space graph and the wall filter; the Fetch compatibility fix under our mujoco."""
import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from gym_episodes import episode

from torchrl_cady.envs import FETCH_REACH_TASK, POINT_MAZE_TASK
from torchrl_cady.envs.fetch import fetch_reach_reward
from torchrl_cady.envs.point_maze import away_from_walls, point_mass_true_graph, point_maze_reward
from torchrl_cady.envs._robotics_compat import joint_type_check_is_broken, patch_joint_accessors
from torchrl_cady.envs.robotics import import_gymnasium_robotics

import_gymnasium_robotics()


def flat(obs_dict):
    return np.concatenate([obs_dict["observation"], obs_dict["desired_goal"]])


def _distance(next_obs, position, goal):
    return torch.linalg.vector_norm(next_obs[:, position] - next_obs[:, goal], dim=-1)


@pytest.mark.parametrize("env_id, reward_fn, seeds, steps, success_of, goal", [
    ("PointMaze_UMazeDense-v3", point_maze_reward, 2, 300, lambda o: _distance(o, slice(0, 2), slice(4, 6)) <= 0.45,
     slice(4, 6)),
    ("FetchReachDense-v4", fetch_reach_reward, 3, 50, lambda o: _distance(o, slice(0, 3), slice(10, 13)) < 0.05,
     slice(10, 13)),
], ids=["point_maze", "fetch_reach"])
def test_reward_and_success_match_the_env(env_id, reward_fn, seeds, steps, success_of, goal):
    for seed in range(seeds):
        obs, action, next_obs, reward, _, success = episode(env_id, seed, flatten=flat)
        assert len(reward) == steps
        torch.testing.assert_close(reward_fn(obs, action, next_obs), reward, atol=1e-12, rtol=0.0)
        assert torch.equal(success_of(next_obs), success.bool())
        goals = next_obs[:, goal]
        assert torch.equal(goals, goals[:1].expand_as(goals))  # passed through: constant in an episode
        if env_id.startswith("Fetch"):
            fingers = torch.cat([next_obs[:, 3:5], next_obs[:, 8:10]], 1)
            assert fingers.abs().max() < 5e-3  # blocked shut: passed through, not modelled


def _maze_step_jacobian(env, state, action):
    def step(x, u):
        env.unwrapped.point_env.set_state(x[:2], x[2:])
        return env.unwrapped.step(u)[0]["observation"] - x

    inputs, rows = np.concatenate([state, action]), []
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-5
        plus, minus = inputs + d, inputs - d
        rows.append((step(plus[:4], plus[4:]) - step(minus[:4], minus[4:])) / 2e-5)
    return np.abs(np.array(rows))


def test_point_mass_graph_holds_away_from_walls_and_the_filter_finds_contact():
    env = gymnasium.make("PointMaze_UMazeDense-v3")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):  # the top corridor's middle cell, centred at (0, 1)
        state = np.concatenate([rng.uniform(-0.2, 0.2, 1), 1 + rng.uniform(-0.2, 0.2, 1), rng.uniform(-2, 2, 2)])
        jacobian = _maze_step_jacobian(env, state, rng.uniform(-1, 1, 2))
        assert torch.equal(torch.as_tensor(jacobian > 1e-6), point_mass_true_graph())
    # Pressed against the top wall (y = 1.5 - radius 0.1), pushing up: contact, flagged
    obs = torch.tensor([[0.0, 1.39, 0.0, 2.0, 0.0, 0.0]], dtype=torch.float64)
    assert not away_from_walls(obs, None, obs).item()
    assert away_from_walls(torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 0.0]]), None, torch.tensor([[0.05, 1.0, 0.0, 0.0, 0.0, 0.0]])).item()
    # a random episode has transitions of both kinds
    obs, action, next_obs, *_ = episode("PointMaze_UMazeDense-v3", 3, flatten=flat)
    free = away_from_walls(obs, action, next_obs)
    assert 0 < free.sum() < len(free)


def test_fetch_joint_accessors_slice_like_the_model_addresses():
    patch_joint_accessors()
    from gymnasium_robotics.utils import mujoco_utils

    for env_id in ("FetchReachDense-v4", "FetchPushDense-v4"):
        env = gymnasium.make(env_id).unwrapped
        env.reset(seed=0)
        model, data = env.model, env.data
        widths = {int(mujoco.mjtJoint.mjJNT_FREE): (7, 6), int(mujoco.mjtJoint.mjJNT_BALL): (4, 3)}
        for j in range(model.njnt):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            nq, nv = widths.get(int(model.jnt_type[j]), (1, 1))
            qadr, vadr = model.jnt_qposadr[j], model.jnt_dofadr[j]
            assert np.array_equal(mujoco_utils.get_joint_qpos(model, data, name), data.qpos[qadr:qadr + nq])
            assert np.array_equal(mujoco_utils.get_joint_qvel(model, data, name), data.qvel[vadr:vadr + nv])
            value = np.arange(nq, dtype=np.float64) + 0.5
            mujoco_utils.set_joint_qpos(model, data, name, value)
            assert np.array_equal(data.qpos[qadr:qadr + nq], value)
        with pytest.raises(KeyError):
            mujoco_utils.get_joint_qpos(model, data, "no such joint")


def test_fetch_compat_is_needed_exactly_from_mujoco_3_12():
    major, minor = (int(x) for x in mujoco.__version__.split(".")[:2])
    assert joint_type_check_is_broken() == ((major, minor) >= (3, 12))


@pytest.mark.parametrize("task", [POINT_MAZE_TASK, FETCH_REACH_TASK], ids=lambda t: t.name)
def test_task_env_passes_torchrl_checks_and_reads_success(task):
    env = task.make_env(seed=0)
    check_env_specs(env, seed=0)
    data = env.rollout(20)
    obs, action, next_obs = data["observation"], data["action"], data["next", "observation"]
    assert obs.shape == (20, task.observation_dim) and obs.dtype == torch.float32
    # the flat observation is observation then desired_goal, in that order
    assert torch.equal(next_obs[:, -data["next", "desired_goal"].shape[-1]:], data["next", "desired_goal"])
    torch.testing.assert_close(task.reward_fn(obs, action, next_obs), data["next", "reward"].squeeze(-1), atol=1e-5, rtol=1e-5)
    assert data["next", task.success_key].shape == (20, 1)
