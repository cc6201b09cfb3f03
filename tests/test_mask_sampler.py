"""TorchRL transform contract tests for CausalMaskSampler: env, batched envs, replay buffer, module."""
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import torchrl_cady.envs  # noqa: F401  (registers the gymnasium id)
from torchrl_cady.causal.mask_sampler import CausalMaskSampler
from torchrl_cady.causal.structure import CausalStructure
from torchrl_cady.envs.cartpole import (
    CARTPOLE_ACTION_NAMES,
    CARTPOLE_ENV_ID,
    CARTPOLE_STATE_NAMES,
    cartpole_reward,
    cartpole_termination,
)
from torchrl_cady.envs.model_env import ModelEnv
from torchrl_cady.world_models import CADYWorldModel

SHAPE = (5, 4)  # [n + p inputs, n outputs] of the cartpole


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def structure(value=None):
    probs = torch.linspace(0.05, 0.95, 20).reshape(SHAPE) if value is None else torch.full(SHAPE, value)
    return CausalStructure(probs, state_names=CARTPOLE_STATE_NAMES, action_names=CARTPOLE_ACTION_NAMES)


def cartpole():
    return GymEnv(CARTPOLE_ENV_ID)


# --- in envs ---------------------------------------------------------------------------------------
def test_single_trans_env_check():
    env = TransformedEnv(cartpole(), CausalMaskSampler(structure()))
    check_env_specs(env)
    assert env.observation_spec["causal_mask"].shape == SHAPE
    assert env.observation_spec["causal_mask"].dtype == torch.bool


def test_serial_trans_env_check():
    env = SerialEnv(2, lambda: TransformedEnv(cartpole(), CausalMaskSampler(structure())))
    check_env_specs(env)


def test_trans_serial_env_check():
    env = TransformedEnv(SerialEnv(2, cartpole), CausalMaskSampler(structure(), dtype=torch.float32))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["causal_mask"].shape == (2, 3, *SHAPE) and td["causal_mask"].dtype == torch.float32


def test_trans_parallel_env_check():
    # fork: spawning two workers costs about 20 s on a 2-core machine
    env = TransformedEnv(ParallelEnv(2, cartpole, mp_start_method="fork"), CausalMaskSampler(structure()))
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_transform_env_writes_a_fresh_mask_on_reset_and_every_step():
    model = CADYWorldModel.from_preset("cartpole", CARTPOLE_STATE_NAMES, CARTPOLE_ACTION_NAMES)
    model.structure.set_probs(structure().probs)
    imagined = ModelEnv(model, cartpole(), cartpole_reward, cartpole_termination,
                        initial_observations=lambda shape: torch.zeros(*shape, 4))
    env = TransformedEnv(imagined, CausalMaskSampler(model.structure))
    check_env_specs(env)
    td = env.rollout(50, break_when_any_done=False, tensordict=env.reset(TensorDict(batch_size=[64])))
    masks = td["causal_mask"].float()  # [64, 50, 5, 4]: the mask each step's prediction used
    assert masks.shape == (64, 50, *SHAPE)
    # the mask written after step t is the one step t + 1 reads (a reset writes a new one)
    kept = ~td["next", "done"][:, :-1].squeeze(-1)
    assert kept.any() and torch.equal(td["next", "causal_mask"][:, :-1][kept], td["causal_mask"][:, 1:][kept])
    assert (masks[:, 1:] != masks[:, :-1]).any()  # resampled every step
    assert torch.allclose(masks.mean((0, 1)), structure().probs, atol=0.05)  # from the structure


@pytest.mark.parametrize("mode", ["most_likely", "full"])
def test_fixed_modes_write_one_graph(mode):
    s = structure()
    env = TransformedEnv(cartpole(), CausalMaskSampler(s, mode=mode))
    check_env_specs(env)
    masks = env.rollout(4)["causal_mask"]
    expected = s.most_likely() if mode == "most_likely" else torch.ones(SHAPE, dtype=torch.bool)
    assert torch.equal(masks, expected.expand_as(masks))


def test_follows_the_shared_structure():
    s = structure(0.2)
    sampler = CausalMaskSampler(s, mode="most_likely")
    assert not sampler(TensorDict())["causal_mask"].any()
    s.set_probs(torch.full(SHAPE, 0.8))  # e.g. after the structure was re-estimated
    assert sampler(TensorDict())["causal_mask"].all()


# --- in a replay buffer ----------------------------------------------------------------------------
@pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
def test_transform_rb(rbclass):
    rb = rbclass(storage=LazyTensorStorage(20), transform=CausalMaskSampler(structure()), batch_size=32)
    rb.extend(TensorDict(observation=torch.randn(20, 4), batch_size=[20]))
    first, second = rb.sample()["causal_mask"], rb.sample()["causal_mask"]
    assert first.shape == (32, *SHAPE) and first.dtype == torch.bool
    assert not torch.equal(first, second)  # a fresh mask per sampled transition
    assert "causal_mask" not in rb.storage[:]  # the stored data is untouched


# --- as a module -----------------------------------------------------------------------------------
@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_transform_no_env(batch):
    td = CausalMaskSampler(structure(), dtype=torch.float64)(TensorDict(batch_size=batch))
    assert td["causal_mask"].shape == (*batch, *SHAPE) and td["causal_mask"].dtype == torch.float64
    assert set(td["causal_mask"].unique().tolist()) <= {0.0, 1.0}


def test_transform_model():
    # sampler then world model in one nn.Sequential: the model uses the sampler's mask
    model = CADYWorldModel.from_preset("cartpole", CARTPOLE_STATE_NAMES, CARTPOLE_ACTION_NAMES)
    pipeline = nn.Sequential(CausalMaskSampler(model.structure, mode="full"), model)
    td = TensorDict(observation=torch.randn(6, 4), action=torch.rand(6, 1), batch_size=[6])
    out = pipeline(td)
    _, loc, _ = model.predict(td["observation"], td["action"], torch.ones(6, *SHAPE))
    assert torch.allclose(out["next", "observation_loc"], loc)


def test_transform_compose():
    samplers = Compose(CausalMaskSampler(structure()), CausalMaskSampler(structure(), out_key="other"))
    env = TransformedEnv(cartpole(), samplers)
    check_env_specs(env)
    td = env.reset()
    assert td["causal_mask"].shape == td["other"].shape == SHAPE


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="mode"):
        CausalMaskSampler(structure(), mode="mean")
    with pytest.raises(TypeError, match="CausalStructure"):
        CausalMaskSampler(torch.ones(SHAPE))
    with pytest.raises(ValueError, match="dtype"):
        CausalMaskSampler(structure(), dtype=torch.int64)
