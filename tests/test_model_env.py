"""Contract and exact-answer tests for ModelEnv, and torchrl's CEMPlanner planning on it."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

import torchrl_cady.envs  # noqa: F401  (registers the gymnasium id)
from torchrl_cady.causal.mask_sampler import CausalMaskSampler
from torchrl_cady.envs.cartpole import (
    CARTPOLE_ACTION_NAMES,
    CARTPOLE_ENV_ID,
    CARTPOLE_STATE_NAMES,
    cartpole_dynamics,
    cartpole_reward,
    cartpole_termination,
)
from torchrl_cady.envs.model_env import ModelEnv
from torchrl_cady.world_models import CADYWorldModel


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def real():
    env = GymEnv(CARTPOLE_ENV_ID)
    env.set_seed(0)
    return env


class TrueCartpole(nn.Module):
    state_dim, action_dim = 4, 1

    def __init__(self):
        super().__init__()
        self.masks = []

    def predict(self, obs, action, mask=None):
        self.masks.append(mask)
        nxt = cartpole_dynamics(obs, action)
        return nxt, nxt, torch.zeros_like(nxt)


def cady():
    return CADYWorldModel.from_preset("cartpole", CARTPOLE_STATE_NAMES, CARTPOLE_ACTION_NAMES)


def small_states(shape):
    return torch.empty(*shape, 4).uniform_(-0.05, 0.05)


def test_passes_check_env_specs_with_cady_inside(real):
    env = ModelEnv(cady(), real, cartpole_reward, cartpole_termination, initial_observations=small_states)
    check_env_specs(env)
    assert not env.batch_locked
    assert set(env.done_keys) == {"done", "terminated", "truncated"}
    assert env.action_spec == real.action_spec


def test_specs_come_from_a_batched_env_without_its_batch_dims():
    batched = SerialEnv(2, lambda: GymEnv(CARTPOLE_ENV_ID))
    env = ModelEnv(cady(), batched, cartpole_reward, cartpole_termination, initial_observations=small_states)
    assert env.batch_size == () and env.observation_spec["observation"].shape == (4,)
    assert env.full_done_spec["done"].shape == (1,)
    check_env_specs(env)


@pytest.mark.parametrize("batch", [(), (7,), (2, 3)])
def test_steps_any_batch_with_the_env_functions(real, batch):
    model = TrueCartpole()
    env = ModelEnv(model, real, cartpole_reward, cartpole_termination, initial_observations=small_states)
    td = env.reset(TensorDict(batch_size=batch))
    assert td["observation"].shape == (*batch, 4) and (td["observation"].abs() <= 0.05).all()
    td["action"] = torch.rand(*batch, 1) * 2 - 1
    out = env.step(td)["next"]
    expected = cartpole_dynamics(td["observation"], td["action"])
    assert torch.equal(out["observation"], expected)
    assert torch.equal(out["reward"], cartpole_reward(td["observation"], td["action"], expected).unsqueeze(-1))
    assert torch.equal(out["terminated"], out["done"]) and not out["truncated"].any()
    assert model.masks == [None]  # no causal_mask in the tensordict: the model draws its own


def test_termination_and_reward_follow_the_functions(real):
    env = ModelEnv(TrueCartpole(), real, cartpole_reward, cartpole_termination, initial_observations=small_states)
    td = env.reset(TensorDict({"observation": torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.2, 3.0]])}, [2]),
                   set_state=True)
    td["action"] = torch.zeros(2, 1)
    out = env.step(td)["next"]
    assert out["terminated"].squeeze(-1).tolist() == [False, True]
    assert out["reward"].squeeze(-1).tolist() == [1.0, 0.0]  # the env pays 0 on the falling step


def test_reset_copies_given_states_or_draws_them(real):
    given = torch.randn(3, 4)
    pool = torch.arange(8.0).reshape(2, 4)
    env = ModelEnv(TrueCartpole(), real, cartpole_reward, initial_observations=pool)
    assert torch.equal(env.reset(TensorDict(observation=given, batch_size=[3]), set_state=True)["observation"], given)
    drawn = env.reset(TensorDict(batch_size=[50]))["observation"]
    assert ((drawn == pool[0]).all(-1) | (drawn == pool[1]).all(-1)).all()
    # default: states from the real env's own reset distribution, U(-0.05, 0.05)
    env = ModelEnv(TrueCartpole(), real, cartpole_reward, num_reset_samples=16)
    drawn = env.reset(TensorDict(batch_size=[40]))["observation"]
    assert drawn.shape == (40, 4) and (drawn.abs() <= 0.05).all() and drawn.unique(dim=0).shape[0] > 1


def test_partial_resets_draw_only_the_done_entries(real):
    env = ModelEnv(TrueCartpole(), real, cartpole_reward, cartpole_termination, initial_observations=small_states)
    start = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.2, 3.0]])
    td = env.reset(TensorDict({"observation": start}, [2]), set_state=True)
    td["action"] = torch.zeros(2, 1)
    _, after = env.step_and_maybe_reset(td)
    assert torch.equal(after["observation"][0], cartpole_dynamics(start[0], torch.zeros(1)))
    assert after["observation"][1].abs().max() <= 0.05  # the fallen pole was reset


def test_reads_the_causal_mask_of_a_mask_sampler(real):
    model = TrueCartpole()
    structure = cady().structure
    env = TransformedEnv(ModelEnv(model, real, cartpole_reward, cartpole_termination, initial_observations=small_states,
                                  mask_key="causal_mask"),
                         CausalMaskSampler(structure, mode="full"))
    check_env_specs(env)
    model.masks.clear()
    env.rollout(3, break_when_any_done=False)
    assert len(model.masks) == 3 and all(m.shape == (5, 4) and m.all() for m in model.masks)


def test_cady_uses_the_given_mask(real):
    # With mode="full" and propagation="mean" a step is exactly the model's mean with all edges.
    model = cady()
    env = TransformedEnv(ModelEnv(model, real, cartpole_reward, cartpole_termination, propagation="mean",
                                  initial_observations=small_states),
                         CausalMaskSampler(model.structure, mode="full"))
    td = env.reset(TensorDict(batch_size=[4]))
    td["action"] = torch.rand(4, 1) * 2 - 1
    out = env.step(td)["next", "observation"]
    _, loc, _ = model.predict(td["observation"], td["action"], torch.ones(4, 5, 4, dtype=torch.bool))
    assert torch.allclose(out, loc)


def test_a_tensordict_world_model_works_through_the_adapter(real):
    step = TensorDictModule(cartpole_dynamics, in_keys=["observation", "action"], out_keys=[("next", "observation")])
    env = ModelEnv(step, real, cartpole_reward, cartpole_termination, initial_observations=small_states)
    check_env_specs(env)
    td = env.reset(TensorDict(batch_size=[3]))
    td["action"] = torch.zeros(3, 1)
    assert torch.equal(env.step(td)["next", "observation"], cartpole_dynamics(td["observation"], td["action"]))


def test_rejects_mismatched_models_and_bad_arguments(real):
    with pytest.raises(ValueError, match="action dim"):
        ModelEnv(CADYWorldModel.from_preset("cartpole", 4, 2), real, cartpole_reward)
    with pytest.raises(TypeError, match="EnvBase"):
        ModelEnv(cady(), "cartpole", cartpole_reward)
    with pytest.raises(TypeError, match="reward_fn"):
        ModelEnv(cady(), real, None)
    with pytest.raises(ValueError, match="initial_observations"):
        ModelEnv(cady(), real, cartpole_reward, initial_observations=torch.zeros(3, 5))
    with pytest.raises(KeyError, match="no observation"):
        ModelEnv(cady(), real, cartpole_reward, obs_key="pixels")


def test_torchrl_cem_planner_plans_on_it_with_cady_inside(real):
    # torchrl's planner starts from N(0, 1) and needs top_k >= 2 (top_k=1 gives a NaN std).
    imagined = ModelEnv(cady(), real, cartpole_reward, cartpole_termination)
    planner = TorchRLCEMPlanner(imagined, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4)
    with torch.no_grad():
        rollout = real.rollout(3, planner)
    assert rollout["action"].shape == (3, 1) and torch.isfinite(rollout["action"]).all()
    assert (rollout["action"].abs() <= 1).all()


def test_torchrl_cem_planner_balances_with_the_true_dynamics(real):
    imagined = ModelEnv(TrueCartpole(), real, cartpole_reward, cartpole_termination)
    planner = TorchRLCEMPlanner(imagined, planning_horizon=8, optim_steps=2, num_candidates=32, top_k=4)
    with torch.no_grad():
        rollout = real.rollout(60, planner)
    assert rollout["next", "reward"].sum() == 60  # a random policy falls after about 29 steps
