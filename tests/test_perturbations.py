"""Contract and exact-answer tests for the perturbation transforms (frozen sensor, noise, control gain)."""
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

import torchrl_cady.envs  # noqa: F401  (registers the cartpole)
from torchrl_cady.envs.cartpole import CARTPOLE_ENV_ID, cartpole_dynamics
from torchrl_cady.envs.diff_drive import DIFF_DRIVE_ENV_ID, diff_drive_dynamics, register_diff_drive
from torchrl_cady.envs.perturbations import ControlGain, FrozenSensor, ObservationNoise

register_diff_drive()


def _env(*transforms, env_id=CARTPOLE_ENV_ID, seed=0, **kwargs):
    base = GymEnv(env_id, **kwargs)
    env = TransformedEnv(base, Compose(*transforms)) if transforms else base
    env.set_seed(seed)
    return env


def _replay(actions):
    """A policy that plays a fixed action sequence, one row per step."""
    step = iter(actions)
    return lambda td: td.set("action", next(step))


def _cartpole_actions(n, seed=0):
    return torch.rand(n, 1, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize(
    "make",
    [
        lambda: FrozenSensor(2, start_step=1),
        lambda: FrozenSensor([0, 3], max_steps=20),
        lambda: ObservationNoise(variance=0.05, seed=0),
        lambda: ObservationNoise(std=[0.1, 0.2, 0.3, 0.4]),
        lambda: ControlGain(0.5, start_step=1),
    ],
)
def test_check_env_specs_on_cartpole(make):
    check_env_specs(_env(make()))


def test_all_perturbations_compose_and_keys_must_be_distinct():
    env = _env(StepCounter(), FrozenSensor(1, start_step=2), ObservationNoise(variance=0.01, seed=0),
               ControlGain(0.7, 1))
    check_env_specs(env)
    env = _env(FrozenSensor(0, start_step=2), ControlGain([0.5, 2.0], 1), env_id=DIFF_DRIVE_ENV_ID)
    check_env_specs(env)
    with pytest.raises(ValueError, match="step_count_key"):
        _env(FrozenSensor(0, start_step=2), FrozenSensor(1, start_step=2)).observation_spec
    check_env_specs(_env(FrozenSensor(0, start_step=2),
                         FrozenSensor(1, start_step=2, step_count_key="s2", value_key="v2")))


def test_argument_validation():
    assert FrozenSensor(0, max_steps=200).start_step == 20
    assert FrozenSensor(0, start_fraction=0.25, max_steps=100).start_step == 25
    assert FrozenSensor(0, max_steps=5).start_step == 1  # o_0 is always live
    for bad in (dict(), dict(start_step=0)):
        with pytest.raises(ValueError):
            FrozenSensor(0, **bad)
    with pytest.raises(ValueError):
        ObservationNoise()
    with pytest.raises(ValueError):
        ObservationNoise(variance=0.1, std=0.1)
    with pytest.raises(ValueError):
        ObservationNoise(variance=-1.0)
    with pytest.raises(ValueError):
        ControlGain(1.0, start_step=-1)
    with pytest.raises(ValueError):
        ControlGain([[1.0]])


def test_frozen_sensor_holds_from_the_right_step_and_live_before():
    k, steps, index = 5, 15, 2
    actions = _cartpole_actions(steps) * 0.2
    reference = _env().rollout(steps, _replay(actions))
    frozen = _env(FrozenSensor(index, start_step=k)).rollout(steps, _replay(actions))
    assert frozen.batch_size == reference.batch_size == (steps,)

    true_obs = torch.cat([reference["observation"][:1], reference["next", "observation"]])  # o_0 .. o_T
    seen = torch.cat([frozen["observation"][:1], frozen["next", "observation"]])
    assert torch.equal(seen[:k], true_obs[:k])  # o_0 .. o_{k-1} live
    assert (seen[k:, index] == true_obs[k - 1, index]).all()  # o_t, t >= k: held at o_{k-1}
    assert (true_obs[k:, index] != true_obs[k - 1, index]).all()  # ... while the true value moves on
    others = [i for i in range(4) if i != index]
    assert torch.equal(seen[:, others], true_obs[:, others])
    assert frozen["next", "frozen_sensor_step"].flatten().tolist() == list(range(1, steps + 1))
    # The env itself is untouched: the next true state follows from the true state.
    assert torch.equal(frozen["next", "reward"], reference["next", "reward"])


def test_frozen_sensor_unfreezes_at_reset():
    env = _env(FrozenSensor([0, 2], start_step=2))
    env.rollout(6, _replay(torch.zeros(6, 1)))
    td = env.reset()
    assert td["frozen_sensor_step"].item() == 0
    torch.testing.assert_close(td["frozen_sensor_value"], td["observation"][[0, 2]])
    td = env.step(td.set("action", torch.tensor([0.3])))
    live = cartpole_dynamics(td["observation"], torch.tensor([0.3]))  # o_1 is live again
    assert torch.equal(td["next", "observation"], live)


def test_frozen_sensor_partial_reset_in_a_batched_env():
    env = TransformedEnv(SerialEnv(2, lambda: GymEnv(CARTPOLE_ENV_ID)), FrozenSensor(1, start_step=2))
    env.set_seed(0)
    td = env.reset()
    for _ in range(3):
        td = env.step(td.set("action", torch.zeros(2, 1)))["next"].clone()
    assert td["frozen_sensor_step"].flatten().tolist() == [3, 3]
    td.set("_reset", torch.tensor([[True], [False]]))
    td = env.reset(td)
    assert td["frozen_sensor_step"].flatten().tolist() == [0, 3]
    torch.testing.assert_close(td["frozen_sensor_value"][0], td["observation"][0, [1]])


def test_noise_has_the_stated_variance_and_std():
    zeros = TensorDict(observation=torch.zeros(20000, 4), batch_size=[20000])
    sample = ObservationNoise(variance=0.05, seed=0)(zeros.clone())["observation"]
    assert sample.var().item() == pytest.approx(0.05, rel=0.1)
    assert sample.mean().abs().item() < 0.01
    sample = ObservationNoise(std=0.3, seed=1)(zeros.clone())["observation"]
    assert sample.var().item() == pytest.approx(0.09, rel=0.1)
    per_dim = ObservationNoise(variance=[0.01, 0.05, 0.1, 0.5], seed=2)(zeros.clone())["observation"]
    np.testing.assert_allclose(per_dim.var(0).numpy(), [0.01, 0.05, 0.1, 0.5], rtol=0.1)
    assert ObservationNoise(std=0.2).variance.item() == pytest.approx(0.04)
    # A seed makes the noise reproducible; without one it follows the global RNG.
    a = ObservationNoise(variance=0.05, seed=3)(zeros[:10].clone())["observation"]
    b = ObservationNoise(variance=0.05, seed=3)(zeros[:10].clone())["observation"]
    assert torch.equal(a, b)


def test_noise_in_env_is_additive_on_the_true_observation():
    steps = 15
    actions = _cartpole_actions(steps) * 0.2
    reference = _env().rollout(steps, _replay(actions))
    noisy = _env(ObservationNoise(variance=0.05, seed=0)).rollout(steps, _replay(actions))
    assert noisy.batch_size == reference.batch_size
    noise = torch.cat([noisy["observation"][:1] - reference["observation"][:1],
                       noisy["next", "observation"] - reference["next", "observation"]])
    assert (noise != 0).all()  # the reset observation is noisy too
    assert 0.025 < noise.var().item() < 0.08
    assert noisy.get(("next", "observation")).dtype == torch.float32


@pytest.mark.parametrize(
    "make",
    [
        lambda: [FrozenSensor(2, start_step=3)],
        lambda: [ObservationNoise(variance=0.05, seed=0)],
        lambda: [FrozenSensor(0, start_step=2), ObservationNoise(std=0.5, seed=1)],
    ],
)
def test_rewards_are_unaffected_by_observation_perturbations(make):
    # Cartpole: same action sequence, same returns and terminations (the perturbed observations
    # would trigger termination far earlier if the env judged them: std 0.5 on theta).
    actions = _cartpole_actions(200, seed=4) * 0.3
    reference = _env(seed=5).rollout(200, _replay(actions))
    perturbed = _env(*make(), seed=5).rollout(200, _replay(actions))
    assert torch.equal(perturbed["next", "reward"], reference["next", "reward"])
    assert torch.equal(perturbed["next", "terminated"], reference["next", "terminated"])

    # Diff drive: a reward that depends on the state (-distance to the waypoint) is unchanged too.
    uniform = torch.rand(40, 2, generator=torch.Generator().manual_seed(0))
    actions = uniform * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
    reference = _env(env_id=DIFF_DRIVE_ENV_ID).rollout(40, _replay(actions))
    perturbed = _env(*[t for t in make()], env_id=DIFF_DRIVE_ENV_ID).rollout(40, _replay(actions))
    assert torch.equal(perturbed["next", "reward"], reference["next", "reward"])
    assert not torch.equal(perturbed["next", "observation"], reference["next", "observation"])


def test_control_gain_scales_actions_from_step_k():
    k, steps, gain = 3, 8, 0.5
    env = _env(ControlGain(gain, start_step=k))
    actions = torch.full((steps, 1), 0.6)
    rollout = env.rollout(steps, _replay(actions))
    assert rollout.batch_size == (steps,)
    assert torch.equal(rollout["action"], actions)  # the data keeps the commanded action
    for t in range(steps):
        applied = actions[t] * (gain if t >= k else 1.0)
        expected = cartpole_dynamics(rollout["observation"][t], applied)
        assert torch.equal(rollout["next", "observation"][t], expected), t
        if t >= k:  # and the commanded action would have given another state
            commanded = cartpole_dynamics(rollout["observation"][t], actions[t])
            assert not torch.equal(rollout["next", "observation"][t], commanded)
    assert rollout["control_gain_step"].flatten().tolist() == list(range(steps))

    # A reset restores the nominal dynamics until step k again.
    td = env.reset()
    td = env.step(td.set("action", torch.tensor([0.6])))
    assert torch.equal(td["next", "observation"], cartpole_dynamics(td["observation"], torch.tensor([0.6])))


def test_control_gain_per_dimension_on_the_diff_drive():
    gains = torch.tensor([0.5, 2.0])
    env = _env(ControlGain(gains, start_step=0), env_id=DIFF_DRIVE_ENV_ID)
    actions = torch.tensor([[0.8, 0.4]]).repeat(5, 1)
    rollout = env.rollout(5, _replay(actions))
    expected = diff_drive_dynamics(rollout["observation"], actions * gains)
    torch.testing.assert_close(rollout["next", "observation"], expected, rtol=0, atol=1e-6)
    assert rollout["next", "observation"][-1, 2].item() == pytest.approx(5 * 0.1 * 0.8, abs=1e-5)
    assert not math.isclose(rollout["next", "observation"][-1, 2].item(), 5 * 0.1 * 0.4)
