"""Contract, exact-answer and "it learns" tests for the PETS ensemble world model."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_cady.world_models.pets import PETS_PRESETS, PETSWorldModel
from torchrl_cady.world_models.training import fit_world_model


def _members_used(model: PETSWorldModel, x: torch.Tensor) -> torch.Tensor:
    """Which member produced each element of ``model.normalized_forward(x)`` (flattened batch)."""
    with torch.no_grad():
        mean, _ = model.normalized_forward(x)
        every, _ = model.member_forward(x)
    gap = (every - mean.unsqueeze(0)).abs().amax(-1).reshape(model.members, -1)
    assert torch.all(gap.min(0).values < 1e-5), "an output matches no member"
    return gap.argmin(0)


def test_cartpole_preset_has_the_papers_parameter_count():
    torch.manual_seed(0)
    model = PETSWorldModel.from_preset("cartpole", 4, 1)
    per_member = (5 * 200 + 200) + 2 * (200 * 200 + 200) + (200 * 8 + 8)
    assert 5 * per_member + 8 == 416_048
    assert model.num_parameters() == 416_048
    # the same ensemble on Pusher (27 inputs, 20 outputs) is the paper's 470,240
    assert PETSWorldModel.from_preset("cartpole", 20, 7).num_parameters() == 470_240
    assert PETSWorldModel.from_preset("pets_s", 4, 1).num_parameters() == 216
    # mbrl-lib's default config, 7 x 4 x 200: REFERENCE section 4 measured 863,864 parameters
    assert PETSWorldModel.from_preset("mbrl_lib", 4, 1).num_parameters() == 863_864
    assert set(PETS_PRESETS) == {"cartpole", "pets_s", "mbrl_lib"}


def test_log_variance_bounds_are_learnable_parameters_shared_by_the_members():
    model = PETSWorldModel(3, 2, members=4, hidden_sizes=(8,))
    names = dict(model.named_parameters())
    assert names["max_logvar"].shape == names["min_logvar"].shape == (3,)
    assert torch.all(model.max_logvar == 0.5) and torch.all(model.min_logvar == -10.0)
    assert [w.shape[0] for w in model.weights] == [4, 4]


def test_shapes_and_input_checks():
    torch.manual_seed(0)
    model = PETSWorldModel(3, 2, members=4, hidden_sizes=(16, 16))
    x = torch.randn(6, 7, 5)
    mean, logvar = model.member_forward(x)
    assert mean.shape == logvar.shape == (4, 6, 7, 3)
    mean, logvar = model.member_forward(torch.randn(4, 6, 5), per_member=True)
    assert mean.shape == (4, 6, 3)
    for propagation in ("ts1", "tsinf"):
        model.member_propagation = propagation
        mean, logvar = model.normalized_forward(x)
        assert mean.shape == logvar.shape == (6, 7, 3)
        assert model.normalized_forward(torch.randn(5))[0].shape == (3,)
        assert model.normalized_forward(torch.randn(0, 5))[0].shape == (0, 3)
    with pytest.raises(ValueError, match="dimension 5"):
        model.normalized_forward(torch.randn(2, 4))
    with pytest.raises(ValueError, match="members"):
        model.member_forward(torch.randn(3, 2, 5), per_member=True)
    with pytest.raises(ValueError, match="propagation"):
        model.member_propagation = "ts2"
    with pytest.raises(ValueError, match="preset"):
        PETSWorldModel.from_preset("nope", 3, 2)


def test_predict_under_no_grad():
    torch.manual_seed(0)
    model = PETSWorldModel(4, 1, members=5, hidden_sizes=(32, 32))
    obs, act = torch.randn(50, 20, 4), torch.randn(50, 20, 1)
    with torch.no_grad():
        sample, loc, scale = model.predict(obs, act)
    for t in (sample, loc, scale):
        assert t.shape == (50, 20, 4) and not t.requires_grad and torch.isfinite(t).all()
    assert torch.all(scale > 0)


def test_tsinf_keeps_the_member_of_every_element_and_ts1_redraws_it():
    torch.manual_seed(0)
    model = PETSWorldModel(3, 1, members=5, hidden_sizes=(16,), member_propagation="tsinf")
    x = torch.randn(8, 10, 4)
    first = _members_used(model, x)
    assert torch.equal(first, torch.arange(80) % 5)  # flat index i -> member i % E
    assert torch.equal(first.reshape(8, 10)[:, 3], torch.full((8,), 3))  # particle k keeps member k % E
    assert torch.equal(_members_used(model, torch.randn(8, 10, 4)), first)

    model.member_propagation = "ts1"
    draws = torch.stack([_members_used(model, x) for _ in range(6)])
    assert (draws[1:] != draws[:-1]).any(1).all()  # a new assignment at every call
    assert torch.equal(torch.bincount(draws[0], minlength=5), torch.full((5,), 16))  # equal shares
    few = _members_used(model, torch.randn(3, 4))
    assert few.unique().numel() == 3  # fewer elements than members: distinct members


def test_mask_is_ignored():
    torch.manual_seed(0)
    model = PETSWorldModel(3, 1, members=2, hidden_sizes=(8,), member_propagation="tsinf")
    obs, act = torch.randn(6, 3), torch.randn(6, 1)
    without = model.predict(obs, act, generator=torch.Generator().manual_seed(1))
    masked = model.predict(obs, act, torch.zeros(6, 4, 3), generator=torch.Generator().manual_seed(1))
    for a, b in zip(without, masked):
        torch.testing.assert_close(a, b)


def test_bound_penalty_and_its_gradient():
    model = PETSWorldModel(4, 1, members=2, hidden_sizes=(8,))
    penalty = model.bound_penalty()
    torch.testing.assert_close(penalty, torch.tensor(0.01 * 4 * (0.5 + 10.0)))
    penalty.backward()
    torch.testing.assert_close(model.max_logvar.grad, torch.full((4,), 0.01))
    torch.testing.assert_close(model.min_logvar.grad, torch.full((4,), -0.01))
    obs, act = torch.randn(16, 4), torch.randn(16, 1)
    with torch.no_grad():
        mean, logvar = model.member_forward(model.inputs(obs, act))
        target = model.output_normalizer.normalize(obs - obs)
        expected = ((mean - target) ** 2 * torch.exp(-logvar) + logvar).mean((1, 2)).sum() + penalty
        torch.testing.assert_close(model.loss(obs, act, obs), expected)


def test_log_variance_stays_within_the_bounds():
    torch.manual_seed(0)
    model = PETSWorldModel(3, 2, members=3, hidden_sizes=(16,))
    with torch.no_grad():
        model.max_logvar.copy_(torch.tensor([0.5, -1.0, 2.0]))
        model.min_logvar.copy_(torch.tensor([-10.0, -3.0, -0.5]))
        model.weights[-1].mul_(1e3)  # raw log-variances far outside the bounds on both sides
        x = 100 * torch.randn(500, 5)
        _, every = model.member_forward(x)
        _, chosen = model.normalized_forward(x)
    low, high = model.min_logvar.detach(), model.max_logvar.detach()
    # The soft clamp can pass the upper bound by log(1 + exp(min - max)): 2.8e-5 for PETS's [-10, 0.5].
    envelope = high + torch.log1p(torch.exp(low - high))
    for logvar in (every, chosen):
        assert torch.all(logvar >= low) and torch.all(logvar <= envelope + 1e-6)
        torch.testing.assert_close(logvar.reshape(-1, 3).amax(0), envelope)  # both bounds are reached
        torch.testing.assert_close(logvar.reshape(-1, 3).amin(0), low)


def test_members_train_on_their_own_bootstrap():
    torch.manual_seed(0)
    model = PETSWorldModel(2, 1, members=3, hidden_sizes=(8,))
    obs, act = torch.randn(3, 20, 2), torch.randn(3, 20, 1)

    def member_grads(next_obs):
        model.zero_grad()
        model.loss(obs, act, next_obs, per_member=True).backward()
        return [w.grad.clone() for w in model.weights]

    base = member_grads(obs + act)
    other = obs + act
    other[1] += 1.0  # only member 1's data changes
    changed = member_grads(other)
    for g0, g1 in zip(base, changed):
        torch.testing.assert_close(g0[[0, 2]], g1[[0, 2]])
        assert not torch.allclose(g0[1], g1[1])
    idx = model.bootstrap_indices(20, generator=torch.Generator().manual_seed(0))
    assert idx.shape == (3, 20) and idx.min() >= 0 and idx.max() < 20


def test_it_learns_a_linear_system():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    a_mat = torch.tensor([[0.9, 0.2, 0.0], [-0.1, 0.8, 0.3], [0.0, 0.0, 1.0]])
    b_mat = torch.tensor([[0.0], [0.5], [0.2]])
    obs = torch.randn(512, 3, generator=g)
    act = torch.rand(512, 1, generator=g) * 2 - 1
    next_obs = obs @ a_mat.T + act @ b_mat.T + 0.01 * torch.randn(512, 3, generator=g)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): next_obs}, [512])
    model = PETSWorldModel(3, 1, members=3, hidden_sizes=(32, 32))
    result = fit_world_model(model, data, epochs=25, batch_size=64, lr=3e-3, tol=0.0, progress=False, generator=g)
    assert result.epochs == 25 and result.train_losses[-1] < result.train_losses[0]
    test_obs = torch.randn(256, 3, generator=g)
    test_act = torch.rand(256, 1, generator=g) * 2 - 1
    delta = test_obs @ a_mat.T + test_act @ b_mat.T - test_obs
    with torch.no_grad():
        _, loc, _ = model.predict(test_obs, test_act)
    mse = (loc - test_obs - delta).pow(2).mean()
    assert mse < 0.02 * delta.var(0).mean()


def test_tensordict_boundary():
    torch.manual_seed(0)
    model = PETSWorldModel(4, 1, members=2, hidden_sizes=(8,))
    td = TensorDict({"observation": torch.randn(5, 3, 4), "action": torch.randn(5, 3, 1)}, [5, 3])
    out = model(td)
    for key in (("next", "observation"), ("next", "observation_loc"), ("next", "observation_scale")):
        assert out.get(key).shape == (5, 3, 4)
    root = PETSWorldModel(4, 1, members=2, hidden_sizes=(8,),
                          out_keys=["observation", "observation_loc", "observation_scale"])
    before = td.get("observation").clone()
    root(td)
    assert not torch.equal(td.get("observation"), before) and td.get("observation_scale").shape == (5, 3, 4)
    with pytest.raises(KeyError, match="action"):
        model(TensorDict({"observation": torch.randn(2, 4)}, [2]))


def test_a_state_dict_saved_with_ensemble_size_loads():
    """Settings saved before ``ensemble_size`` was renamed ``members`` still load (and still refuse a mismatch)."""
    saved = PETSWorldModel(3, 1, members=2, hidden_sizes=(8,)).state_dict()
    saved["_extra_state"] = {"settings": {"activation": "silu", "ensemble_size": 2, "hidden_sizes": [8]}}
    model = PETSWorldModel(3, 1, members=2, hidden_sizes=(8,))
    model.load_state_dict(saved)
    assert torch.equal(model.weights[0], saved["weights.0"])
    with pytest.raises(ValueError, match="members: 2 in the state dict, 3 in this model"):
        PETSWorldModel(3, 1, members=3, hidden_sizes=(8,)).load_state_dict(saved)
