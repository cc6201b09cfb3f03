"""PartialStateModel: passthrough entries copied, the rest the inner model's, usable everywhere a model is."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_cady.causal import CausalStructure, estimate_causal_structure
from torchrl_cady.envs.model_env import ModelEnv
from torchrl_cady.envs.pusher import (
    PUSHER_ACTION_NAMES,
    PUSHER_DYNAMIC_INDEX,
    PUSHER_DYNAMIC_STATE_NAMES,
    PUSHER_ENV_ID,
    PUSHER_GOAL_INDEX,
    pusher_reward,
    pusher_termination,
)
from torchrl_cady.planners import CEMPlanner
from torchrl_cady.world_models import CADYWorldModel, GaussianNLLLoss, PETSWorldModel, fit_world_model
from torchrl_cady.world_models.partial import PartialStateModel

# Full observation [x, c0, v, c1]: x and v are modelled, c0 and c1 are constant within an episode.
MODELLED = (0, 2)
NAMES = dict(state_names=["x", "v"], action_names=["u"])


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Models this small gain nothing from intra-op threads, and lose a lot on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def cady(structure=None, **kwargs):
    return CADYWorldModel(NAMES["state_names"], NAMES["action_names"], structure=structure, **kwargs)


def synthetic(n=512, seed=0):
    """x' = x + 0.1 v, v' = v + 0.1 u, and two constants per transition (on a scale of 10)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    obs[:, [1, 3]] *= 10.0
    act = torch.randn(n, 1, generator=g)
    nxt = obs.clone()
    nxt[:, 0] = obs[:, 0] + 0.1 * obs[:, 2]
    nxt[:, 2] = obs[:, 2] + 0.1 * act[:, 0]
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])


def test_passthrough_copied_and_modelled_entries_are_the_inner_models():
    torch.manual_seed(0)
    index = (4, 0, 2)  # unsorted on purpose: the inner model's state order
    inner = CADYWorldModel(3, 2)
    model = PartialStateModel(inner, 6, index)
    assert model.state_dim == 6 and model.action_dim == 2 and model.passthrough_index.tolist() == [1, 3, 5]
    obs, act = torch.randn(4, 5, 6), torch.randn(4, 5, 2)
    mask = inner.structure.sample((4, 5))
    sample, loc, scale = model.predict(obs, act, mask, generator=torch.Generator().manual_seed(3))
    ref = inner.predict(obs[..., list(index)], act, mask, generator=torch.Generator().manual_seed(3))
    for full, part in zip((sample, loc, scale), ref):
        assert full.shape == (4, 5, 6)
        assert torch.equal(full[..., list(index)], part)
    for full in (sample, loc):
        assert torch.equal(full[..., [1, 3, 5]], obs[..., [1, 3, 5]])
    assert torch.equal(scale[..., [1, 3, 5]], torch.zeros(4, 5, 3))
    assert bool((scale[..., list(index)] > 0).all())


def test_gradients_flow_through_both_parts():
    model = PartialStateModel(cady(), 4, MODELLED)
    obs = torch.randn(3, 4, requires_grad=True)
    _, loc, _ = model.predict(obs, torch.zeros(3, 1))
    loc.sum().backward()
    assert torch.equal(obs.grad[:, [1, 3]], torch.ones(3, 2))  # passthrough: d next / d obs = 1
    assert obs.grad[:, list(MODELLED)].abs().sum() > 0


def test_fit_world_model_learns_through_the_wrapper():
    torch.manual_seed(0)
    data = synthetic()
    model = PartialStateModel(cady(CausalStructure.full(**NAMES), hidden_sizes=(8, 8)), 4, MODELLED)
    result = fit_world_model(model, data, epochs=20, batch_size=32, progress=False,
                             generator=torch.Generator().manual_seed(0))
    assert result.train_losses[-1] < result.train_losses[0]
    # The normalisers saw the modelled entries only: the constants' scale of 10 is not in them.
    assert model.input_normalizer.mean.shape == (3,) and model.output_normalizer.std.shape == (2,)
    test = synthetic(256, seed=1)
    with torch.no_grad():
        _, loc, _ = model.predict(test["observation"], test["action"])
    nxt, obs = test["next", "observation"], test["observation"]
    assert torch.equal(loc[:, [1, 3]], nxt[:, [1, 3]])
    delta_var = (nxt - obs)[:, list(MODELLED)].var(0).sum()
    mse = (loc - nxt)[:, list(MODELLED)].pow(2).mean(0).sum()
    assert mse < 0.05 * delta_var

    # The causal structure of the modelled entries, through the wrapper, equals the inner model's.
    ours = estimate_causal_structure(model, obs, test["action"], steps=16)
    theirs = estimate_causal_structure(model.world_model, obs[:, list(MODELLED)], test["action"], steps=16)
    assert ours.state_names == ("x", "v") and ours.action_names == ("u",)
    assert torch.equal(ours.probs, theirs.probs)
    # The strongest parent of d x is v, and of d v it is u.
    assert ours.probs[:, 0].argmax().item() == 1 and ours.probs[:, 1].argmax().item() == 2


def test_tensordict_boundary():
    torch.manual_seed(0)
    model = PartialStateModel(cady(), 4, MODELLED)
    assert model.in_keys == ["observation", "action"] and model.mask_key == "causal_mask"
    td = synthetic(6)
    mask = torch.zeros(6, 3, 2)
    mask[:, 2, 1] = 1.0
    td["causal_mask"] = mask
    out = model(td.clone())
    for key in model.out_keys:
        assert out[key].shape == (6, 4)
    _, loc, _ = model.predict(td["observation"], td["action"], mask)
    assert torch.equal(out["next", "observation_loc"], loc)  # the TensorDict's mask was used
    assert torch.equal(out["next", "observation"][:, [1, 3]], td["observation"][:, [1, 3]])
    with pytest.raises(KeyError, match="action"):
        model(TensorDict({"observation": torch.zeros(2, 4)}, [2]))

    # Keys are the inner model's: root out_keys, as torchrl's ModelBasedEnvBase expects.
    root = PartialStateModel(cady(out_keys=["observation", "observation_loc", "observation_scale"]), 4, MODELLED)
    out = root(TensorDict({"observation": torch.zeros(2, 4), "action": torch.zeros(2, 1)}, [2]))
    assert out["observation"].shape == (2, 4) and "next" not in out.keys()

    loss = GaussianNLLLoss(model)(td)["loss_nll"]
    assert loss.shape == () and torch.isfinite(loss)


def test_module_plumbing():
    inner = cady()
    model = PartialStateModel(inner, 4, MODELLED)
    assert model.num_parameters() == inner.num_parameters() == sum(p.numel() for p in model.parameters())
    assert model.structure is inner.structure and model.input_normalizer is inner.input_normalizer
    state = model.state_dict()
    assert set(state) == {f"world_model.{k}" for k in inner.state_dict()}
    model.fit_normalizers(*(synthetic(32)[k] for k in ("observation", "action", ("next", "observation"))))
    copy = PartialStateModel(cady(), 4, MODELLED)
    copy.load_state_dict(model.state_dict())
    assert torch.equal(copy.world_model.input_normalizer.mean, inner.input_normalizer.mean)
    model.eval()
    assert not inner.training
    model.train()
    assert inner.training
    x = model.inputs(torch.zeros(5, 4), torch.zeros(5, 1))
    assert x.shape == (5, 3)
    mean, logvar = model.normalized_forward(x, torch.ones(5, 3, 2))
    assert mean.shape == logvar.shape == (5, 2)


def test_pets_inner_model():
    torch.manual_seed(0)
    inner = PETSWorldModel(2, 1, members=3, hidden_sizes=(16, 16), member_propagation="tsinf")
    model = PartialStateModel(inner, 4, MODELLED)
    assert getattr(model, "structure", None) is None  # planners then draw no masks
    data = synthetic(256)
    result = fit_world_model(model, data, epochs=10, batch_size=32, progress=False,
                             generator=torch.Generator().manual_seed(0))
    assert result.train_losses[-1] < result.train_losses[0]
    obs, act = data["observation"], data["action"]
    with torch.no_grad():
        sample, loc, scale = model.predict(obs, act)
        _, ref_loc, _ = inner.predict(obs[:, list(MODELLED)], act)
    assert torch.equal(loc[:, list(MODELLED)], ref_loc)  # tsinf: same member per element
    assert torch.equal(sample[:, [1, 3]], obs[:, [1, 3]]) and not scale[:, [1, 3]].any()
    idx = inner.bootstrap_indices(256)
    loss = model.loss(obs[idx], act[idx], data["next", "observation"][idx], per_member=True)
    assert loss.shape == () and torch.isfinite(loss)


def test_bad_input():
    with pytest.raises(ValueError, match="outside"):
        PartialStateModel(cady(), 4, [0, 4])
    with pytest.raises(ValueError, match="outside"):
        PartialStateModel(cady(), 4, [-1, 0])
    with pytest.raises(ValueError, match="repeats"):
        PartialStateModel(cady(), 4, [2, 2])
    with pytest.raises(ValueError, match="predicts 2 state entries but modelled_index selects 3"):
        PartialStateModel(cady(), 4, [0, 1, 2])
    with pytest.raises(ValueError, match="integers"):
        PartialStateModel(cady(), 4, [0.0, 1.0])
    with pytest.raises(ValueError, match="non-empty"):
        PartialStateModel(cady(), 4, [])
    with pytest.raises(TypeError, match="GaussianWorldModel"):
        PartialStateModel(torch.nn.Linear(2, 2), 4, MODELLED)
    model = PartialStateModel(cady(), 4, MODELLED)
    with pytest.raises(ValueError, match="observation must end in dimension 4"):
        model.predict(torch.zeros(3, 2), torch.zeros(3, 1))  # the sliced obs is not accepted
    with pytest.raises(ValueError, match="next observation must end in dimension 4"):
        model.loss(torch.zeros(3, 4), torch.zeros(3, 1), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="action must end in dimension 1"):
        model.predict(torch.zeros(3, 4), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="causal mask"):
        model.predict(torch.zeros(3, 4), torch.zeros(3, 1), torch.ones(3, 5, 4))  # a full-size mask


def test_pusher_model_env_and_planner():
    """The Pusher world model: 20 modelled entries, the goal copied; ModelEnv and CEM run on 23 dims."""
    torch.manual_seed(0)
    real = TransformedEnv(GymEnv(PUSHER_ENV_ID), DoubleToFloat())
    inner = CADYWorldModel.from_preset("pusher", PUSHER_DYNAMIC_STATE_NAMES, PUSHER_ACTION_NAMES)
    model = PartialStateModel(inner, 23, PUSHER_DYNAMIC_INDEX)
    imagined = ModelEnv(model, real, pusher_reward, pusher_termination, num_reset_samples=4)
    check_env_specs(imagined)
    start = imagined.reset(TensorDict(batch_size=[3]))
    traj = imagined.rollout(4, auto_reset=False, break_when_any_done=False, tensordict=start)
    goal = traj["next", "observation"][..., list(PUSHER_GOAL_INDEX)]
    assert torch.equal(goal, start["observation"][:, None, list(PUSHER_GOAL_INDEX)].expand_as(goal))

    planner = CEMPlanner(model, pusher_reward, pusher_termination, real.action_spec,
                         horizon=3, population=20, iterations=2)
    td = planner(real.reset())
    assert td["action"].shape == (7,) and bool((td["action"].abs() <= 2.0).all())
