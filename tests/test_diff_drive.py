"""Contract and exact-answer tests for the differential-drive env, its missions, objective and kinematics
model (the controller and the mission plot are the robustness recipe's: tests/test_robustness.py)."""
import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from torchrl_cady.envs import ControlGain
from torchrl_cady.envs.diff_drive import (
    DIFF_DRIVE_ACTION_NAMES,
    DIFF_DRIVE_ENV_ID,
    DIFF_DRIVE_STATE_NAMES,
    DIFF_DRIVE_TARGET_NAMES,
    DIFF_DRIVE_TASK,
    MISSIONS,
    OMEGA_MAX,
    DiffDriveEnv,
    DiffDriveKinematics,
    Mission,
    diff_drive_dynamics,
    diff_drive_mission_task,
    diff_drive_reward,
    diff_drive_target_reward,
    diff_drive_target_termination,
    diff_drive_true_graph,
    make_mission_env,
    random_mission,
    register_diff_drive,
    terrain_speed_factor,
    wrap_angle,
)
from torchrl_cady.world_models import PartialStateModel

register_diff_drive()


def _pure_pursuit(obs, target):
    """Turn towards the target, drive forward when roughly facing it, slow down near it."""
    dx, dy = float(target[0] - obs[0]), float(target[1] - obs[1])
    alpha = wrap_angle(math.atan2(dy, dx) - float(obs[2]))
    omega = float(np.clip(2.0 * alpha, -OMEGA_MAX, OMEGA_MAX))
    v = min(math.hypot(dx, dy), 1.0) * max(math.cos(alpha), 0.0)
    return np.array([v, omega], np.float32)


def _recorded(actions):
    """:func:`_pure_pursuit`, appending every action to ``actions``."""
    return lambda obs, target: actions.append(_pure_pursuit(obs, target)) or actions[-1]


def _transitions(states, actions):
    """``(obs, next_obs, actions)`` tensors of an episode's states ``[T + 1, n]`` and actions."""
    return torch.as_tensor(states[:-1]), torch.as_tensor(states[1:]), torch.as_tensor(np.stack(actions))


def _run(env, policy, seed=0):
    obs, info = env.reset(seed=seed)
    states, rewards, infos = [obs], [], [info]
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, info["target"]))
        states.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return np.stack(states), np.array(rewards), infos, terminated, truncated


@pytest.mark.filterwarnings("ignore:.*(symmetric|infinity).*")
def test_gymnasium_check_env():
    check_env(gymnasium.make(DIFF_DRIVE_ENV_ID).unwrapped)
    check_env(gymnasium.make(DIFF_DRIVE_ENV_ID, mission="mission2", render_mode="rgb_array").unwrapped)


def test_torchrl_check_env_specs_and_info_reader():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(DIFF_DRIVE_ENV_ID)
    env.set_seed(0)
    check_env_specs(env)
    assert env.action_spec.space.low.tolist() == pytest.approx([-1.0, -math.pi / 3])
    assert env.action_spec.space.high.tolist() == pytest.approx([1.0, math.pi / 3])
    assert env.observation_spec["observation"].shape == (3,)

    # torchrl can read the waypoint bookkeeping from info, for a planner to sync its objective.
    env = GymEnv(DIFF_DRIVE_ENV_ID, mission="mission2").auto_register_info_dict()
    check_env_specs(env)
    rollout = env.rollout(3)
    assert rollout["next", "waypoint_index"].dtype == torch.int64
    assert rollout["next", "target"].shape == (3, 2)


def test_registration_spaces_and_names():
    register_diff_drive()
    env = gymnasium.make(DIFF_DRIVE_ENV_ID)
    assert env.spec.max_episode_steps is None  # each mission brings its own limit
    base = env.unwrapped
    assert base.action_space == gymnasium.spaces.Box(
        np.array([-1.0, -math.pi / 3], np.float32), np.array([1.0, math.pi / 3], np.float32), dtype=np.float32
    )
    assert base.observation_space.shape == (3,) and base.observation_space.dtype == np.float32
    assert DIFF_DRIVE_STATE_NAMES == ("x", "y", "theta") == DIFF_DRIVE_TASK.state_names
    assert DIFF_DRIVE_ACTION_NAMES == ("v", "omega") == DIFF_DRIVE_TASK.action_names
    assert gymnasium.make(DIFF_DRIVE_ENV_ID, mission="mission2").unwrapped.mission is MISSIONS["mission2"]


def test_one_step_matches_hand_derivation():
    x, y, theta, v, omega, dt = 1.0, -2.0, 0.3, 0.6, 0.5, 0.1
    expected = [x + dt * v * math.cos(theta), y + dt * v * math.sin(theta), theta + dt * omega]
    out = diff_drive_dynamics(torch.tensor([x, y, theta], dtype=torch.float64),
                              torch.tensor([v, omega], dtype=torch.float64))
    assert out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), expected, rtol=0, atol=1e-12)

    env = DiffDriveEnv(waypoints=[(4.0, 2.0)])
    env.reset(seed=0)
    env._state = np.array([x, y, theta], np.float32)
    obs, reward, terminated, truncated, info = env.step(np.array([v, omega], np.float32))
    np.testing.assert_allclose(obs, expected, rtol=0, atol=1e-6)
    assert reward == pytest.approx(-math.hypot(4.0 - expected[0], 2.0 - expected[1]), abs=1e-5)
    assert (terminated, truncated, int(info["waypoint_index"])) == (False, False, 0)
    assert float(info["distance_travelled"]) == pytest.approx(dt * v, abs=1e-6)


def test_actions_are_clipped_and_batched():
    obs = torch.tensor([0.5, 0.5, 1.0])
    assert torch.equal(
        diff_drive_dynamics(obs, torch.tensor([3.0, -9.0])), diff_drive_dynamics(obs, torch.tensor([1.0, -OMEGA_MAX]))
    )
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(4, 5, 3, generator=gen)
    action = torch.rand(4, 5, 2, generator=gen) * 2 - 1
    batched = diff_drive_dynamics(obs, action, slip=0.1, terrain=0.3)
    assert batched.shape == (4, 5, 3)
    for i in range(4):
        for j in range(5):
            single = diff_drive_dynamics(obs[i, j], action[i, j], slip=0.1, terrain=0.3)
            torch.testing.assert_close(batched[i, j], single, rtol=0, atol=1e-7)


def test_heading_is_continuous_unless_wrapped():
    obs = torch.tensor([0.0, 0.0, 3.1])
    turn = torch.tensor([0.0, 1.0])
    assert diff_drive_dynamics(obs, turn)[2].item() == pytest.approx(3.2)  # no 2 pi jump in the delta
    assert diff_drive_dynamics(obs, turn, wrap_theta=True)[2].item() == pytest.approx(3.2 - 2 * math.pi)
    angles = torch.linspace(-10, 10, 101)
    wrapped = wrap_angle(angles)
    assert ((wrapped >= -math.pi) & (wrapped < math.pi)).all()
    torch.testing.assert_close(torch.cos(wrapped), torch.cos(angles), atol=1e-5, rtol=0)


@pytest.mark.parametrize("terrain", [0.0, 0.4])
def test_true_graph_matches_jacobian_sparsity(terrain):
    graph = diff_drive_true_graph(terrain=bool(terrain))
    assert graph.shape == (5, 3) and graph.dtype == torch.bool
    assert int(graph.sum()) == (9 if terrain else 5)

    def delta(inputs):
        obs, action = inputs[:3], inputs[3:]
        return diff_drive_dynamics(obs, action, slip=(0.2, 0.1), terrain=terrain) - obs

    point = torch.tensor([0.3, -0.7, 0.9, 0.6, 0.4], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(delta, point)  # [output, input]
    assert torch.equal(jac.T.abs() > 1e-9, graph)
    if not terrain:
        assert torch.equal(DIFF_DRIVE_TASK.truth(), graph)
        # rows x, y, theta, v, omega; columns dx, dy, dtheta
        assert graph[[2, 3], 0].all() and graph[[2, 3], 1].all() and graph[4, 2] and int(graph[:, 2].sum()) == 1


@pytest.mark.parametrize("name", ["mission1", "mission2"])
def test_pure_pursuit_completes_missions(name):
    env = gymnasium.make(DIFF_DRIVE_ENV_ID, mission=name)
    mission = env.unwrapped.mission
    states, rewards, infos, terminated, truncated = _run(env, _pure_pursuit)
    assert terminated and not truncated
    assert len(rewards) < mission.max_steps
    final = infos[-1]
    assert bool(final["success"]) and int(final["waypoint_index"]) == len(mission.waypoints)
    assert not any(bool(info["success"]) for info in infos[:-1])
    path_length = np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1).sum()
    assert float(final["distance_travelled"]) == pytest.approx(path_length, rel=1e-4)
    assert np.all(rewards <= 0)
    # The waypoint index only ever moves forward, one reached waypoint at a time.
    index = np.array([int(info["waypoint_index"]) for info in infos])
    assert np.all(np.diff(index) >= 0) and np.all(np.diff(index) <= 1)
    np.testing.assert_allclose(env.unwrapped.trajectory, states[:, :2])


def test_missions_differ_in_difficulty():
    easy, hard = MISSIONS["mission1"], MISSIONS["mission2"]
    assert len(hard.waypoints) > len(easy.waypoints) and hard.reach_radius < easy.reach_radius
    used = {}
    for name in ("mission1", "mission2"):
        _, rewards, _, terminated, _ = _run(DiffDriveEnv(name), _pure_pursuit)
        assert terminated
        used[name] = len(rewards) / MISSIONS[name].max_steps
    assert used["mission2"] > used["mission1"]  # less time to spare


def test_truncated_at_time_limit():
    env = DiffDriveEnv(waypoints=[(5.0, 0.0)], max_steps=7)
    env.reset(seed=0)
    for step in range(7):
        _, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        assert reward == pytest.approx(-5.0) and not terminated
        assert truncated == (step == 6)
    assert not bool(info["success"]) and int(info["waypoint_index"]) == 0


@pytest.mark.filterwarnings("ignore:.*(symmetric|infinity).*")
def test_observe_target_appends_the_active_waypoint():
    from torchrl.envs.utils import check_env_specs

    check_env(DiffDriveEnv("mission2", observe_target=True))
    env = make_mission_env("mission1", observe_target=True)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (6,) and len(DIFF_DRIVE_TARGET_NAMES) == 3
    plain = DiffDriveEnv("mission1")
    env = DiffDriveEnv("mission1", observe_target=True)
    obs, info = env.reset(seed=0)
    state, _ = plain.reset(seed=0)
    last = len(MISSIONS["mission1"].waypoints) - 1
    while True:  # the state is unchanged; the target is info's, the flag says it is the last one
        np.testing.assert_array_equal(obs[:3], state)
        np.testing.assert_array_equal(obs[3:5], info["target"])
        assert obs[5] == float(int(info["waypoint_index"]) >= last)
        action = _pure_pursuit(obs, info["target"])
        obs, reward, terminated, truncated, info = env.step(action)
        state, plain_reward, *_ = plain.step(action)
        assert reward == plain_reward
        if terminated or truncated:
            break
    assert terminated and obs[5] == 1.0


@pytest.mark.parametrize("name", ["mission1", "mission2"])
def test_target_reward_and_termination_match_the_env(name):
    """Step by step and batched over the episode, as the planners call them."""
    env, actions = DiffDriveEnv(name, observe_target=True), []
    states, rewards, _, terminated, _ = _run(env, _recorded(actions))
    obs, next_obs, actions = _transitions(states, actions)
    ours = diff_drive_target_reward(obs, actions, next_obs)
    torch.testing.assert_close(ours, torch.as_tensor(rewards, dtype=torch.float32), atol=1e-5, rtol=0)
    done = diff_drive_target_termination(obs, actions, next_obs, reach_radius=MISSIONS[name].reach_radius)
    assert terminated and done.tolist() == [False] * (len(rewards) - 1) + [True]
    for t in range(len(rewards)):  # one transition at a time, too
        assert float(diff_drive_target_reward(obs[t], actions[t], next_obs[t])) == pytest.approx(rewards[t], abs=1e-5)
    # a diverged imagined state terminates; a state-only observation is refused with the fix
    assert diff_drive_target_termination(obs[:1], None, torch.full((1, 6), float("nan")), reach_radius=0.3).item()
    with pytest.raises(ValueError, match="observe_target=True"):
        diff_drive_target_reward(obs[:, :3], actions, next_obs[:, :3])


def test_mission_task_passes_the_target_through_the_model():
    task = diff_drive_mission_task("mission2")
    assert task.state_names == DIFF_DRIVE_STATE_NAMES and task.modelled_index == (0, 1, 2)
    assert task.all_observation_names == DIFF_DRIVE_STATE_NAMES + DIFF_DRIVE_TARGET_NAMES
    assert torch.equal(task.truth(), diff_drive_true_graph()) and task.termination_fn.keywords == {"reach_radius": 0.2}
    assert int(diff_drive_mission_task("mission1", terrain=0.3).truth().sum()) == 9
    from torchrl_cady.world_models import CADYWorldModel

    model = task.wrap_model(CADYWorldModel.from_preset("diff_drive", DIFF_DRIVE_STATE_NAMES, DIFF_DRIVE_ACTION_NAMES))
    assert isinstance(model, PartialStateModel)
    rollout = task.make_env(seed=0).rollout(3)
    obs = rollout["observation"]
    next_obs, _, scale = model.predict(obs, rollout["action"])
    assert torch.equal(next_obs[:, 3:], obs[:, 3:]) and bool((scale[:, 3:] == 0).all())


@pytest.mark.parametrize("observe_target", [False, True])
def test_kinematics_is_a_perfect_model(observe_target):
    from tensordict import TensorDict

    env, actions = DiffDriveEnv("mission1", slip=0.1, observe_target=observe_target), []
    states, *_ = _run(env, _recorded(actions))
    obs, next_obs, actions = _transitions(states, actions)
    model = DiffDriveKinematics(observe_target=observe_target, slip=0.1)
    assert model.state_dim == obs.shape[-1] and model.action_dim == 2
    predicted, loc, scale = model.predict(obs, actions)
    # the state exactly as the env steps it; the target held, as every imagined step of a plan holds it
    torch.testing.assert_close(predicted[:, :3], next_obs[:, :3], atol=1e-6, rtol=0)
    assert torch.equal(predicted[:, 3:], obs[:, 3:]) and torch.equal(loc, predicted) and not scale.any()
    states = model.rollout(obs[:1], actions[:5, None])  # the shared rollout, over predict
    torch.testing.assert_close(states[1:, 0, :3], next_obs[:5, :3], atol=1e-5, rtol=0)
    td = model(TensorDict(observation=obs, action=actions, batch_size=[len(obs)]))
    assert torch.equal(td["next", "observation"], predicted)


def test_random_missions_are_seeded_and_spaced():
    mission = random_mission(3, waypoints=5, arena=3.0, min_gap=1.0, reach_radius=0.3, max_steps=400)
    assert mission == random_mission(3, waypoints=5, arena=3.0, min_gap=1.0, reach_radius=0.3, max_steps=400)
    gaps = np.linalg.norm(np.diff(np.asarray([(0.0, 0.0), *mission.waypoints]), axis=0), axis=1)
    assert len(mission.waypoints) == 5 and gaps.min() >= 1.0 and np.abs(mission.waypoints).max() <= 3.0


def test_reward_function():
    next_obs = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    reward = diff_drive_reward(None, None, next_obs, torch.tensor([0.0, 0.0]))
    assert reward.dtype == torch.float64 and reward.tolist() == [-5.0, 0.0]


def test_slip_scales_the_commands():
    obs = torch.tensor([0.2, -0.1, 0.7], dtype=torch.float64)
    action = torch.tensor([0.8, 0.6], dtype=torch.float64)
    plain = diff_drive_dynamics(obs, action) - obs
    torch.testing.assert_close(diff_drive_dynamics(obs, action, slip=0.25) - obs, 0.75 * plain)
    both = diff_drive_dynamics(obs, action, slip=(0.5, 0.0)) - obs
    torch.testing.assert_close(both[:2], 0.5 * plain[:2])
    torch.testing.assert_close(both[2], plain[2])
    with pytest.raises(ValueError):
        diff_drive_dynamics(obs, action, slip=1.5)

    env = DiffDriveEnv(slip=0.25)
    obs, _ = env.reset(seed=0)
    next_obs, *_ = env.step(np.array([1.0, 0.5], np.float32))
    np.testing.assert_allclose(next_obs - obs, [0.075, 0.0, 0.0375], atol=1e-6)


def test_terrain_scales_speed_by_position():
    assert float(terrain_speed_factor(torch.tensor(1.0), torch.tensor(1.0), 0.4)) == pytest.approx(0.6)
    assert float(terrain_speed_factor(torch.tensor(1.0), torch.tensor(-1.0), 0.4)) == pytest.approx(1.0)
    assert float(terrain_speed_factor(torch.tensor(1.0), torch.tensor(1.0), 0.0)) == 1.0
    action = torch.tensor([1.0, 0.3], dtype=torch.float64)
    for x, y, factor in [(1.0, 1.0, 0.6), (1.0, -1.0, 1.0), (0.0, 0.0, 0.8)]:
        obs = torch.tensor([x, y, 0.4], dtype=torch.float64)
        plain = diff_drive_dynamics(obs, action) - obs
        rough = diff_drive_dynamics(obs, action, terrain=0.4) - obs
        torch.testing.assert_close(rough[:2], factor * plain[:2])
        torch.testing.assert_close(rough[2], plain[2])  # turning is unaffected

    env = DiffDriveEnv(start=(1.0, 1.0, 0.0), terrain=0.4)
    obs, _ = env.reset(seed=0)
    next_obs, *_ = env.step(np.array([1.0, 0.0], np.float32))
    assert next_obs[0] - obs[0] == pytest.approx(0.06, abs=1e-6)


def test_custom_mission_and_validation():
    env = DiffDriveEnv(waypoints=[(0.45, 0.0), (0.45, 0.05)], reach_radius=0.1, start=(0.0, 0.0, 0.0))
    assert env.mission.name == "custom" and env.max_steps == MISSIONS["mission1"].max_steps
    obs, info = env.reset(seed=0)
    for _ in range(4):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
    # Both waypoints lie within the radius of (0.4, 0): reached in the same step.
    assert terminated and int(info["waypoint_index"]) == 2 and bool(info["success"])
    with pytest.raises(ValueError):
        Mission([])
    with pytest.raises(ValueError):
        DiffDriveEnv("mission3")
    noisy = DiffDriveEnv(reset_noise=0.1)
    first, _ = noisy.reset(seed=1)
    assert np.array_equal(first, noisy.reset(seed=1)[0]) and not np.array_equal(first, np.zeros(3))


def test_render():
    env = DiffDriveEnv("mission2", render_mode="rgb_array")
    _run(env, _pure_pursuit)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[-1] == 3 and frame.dtype == np.uint8 and (frame != 255).any()
    assert DiffDriveEnv().render() is None
