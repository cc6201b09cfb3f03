import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_cady.causal import CausalStructure
from torchrl_cady.world_models import CADYWorldModel, default_hidden_sizes, fit_world_model, make_optimizer
from torchrl_cady.world_models import _fused as fused_module

CARTPOLE = (["x", "x_dot", "theta", "theta_dot"], ["force"])


def test_parameter_counts_match_the_paper():
    assert CADYWorldModel.from_preset("cartpole", *CARTPOLE).num_parameters() == 230
    assert CADYWorldModel.from_preset("diff_drive", ["x", "y", "theta"], ["v", "omega"]).num_parameters() == 1638
    # the log-variance bounds are buffers, not parameters
    names = {n for n, _ in CADYWorldModel.from_preset("cartpole", *CARTPOLE).named_buffers()}
    assert {"min_logvar", "max_logvar"} <= names


def test_default_mask_mode_is_soft_gates():
    # the measured best (docs/concepts.md): p as soft gates, nothing drawn, so a call is deterministic
    model = CADYWorldModel.from_preset("cartpole", *CARTPOLE)
    assert model.mask_mode == "expected" and CADYWorldModel(3, 2).mask_mode == "expected"
    torch.manual_seed(0)
    obs, act = torch.randn(16, 4), torch.randn(16, 1)
    loc = model.predict(obs, act)[1]
    halves = torch.full((16, 5, 4), 0.5)  # the initial structure's p, given as the mask
    assert torch.equal(model.predict(obs, act)[1], loc)
    assert torch.allclose(model.predict(obs, act, halves)[1], loc, atol=1e-6)


def test_masks_resampled_every_call_and_explicit_mask_honoured():
    torch.manual_seed(0)
    model = CADYWorldModel.from_preset("cartpole", *CARTPOLE, mask_mode="sample")  # p = 0.5 everywhere
    obs, act = torch.randn(16, 4), torch.randn(16, 1)
    _, loc1, _ = model.predict(obs, act)
    _, loc2, _ = model.predict(obs, act)
    assert not torch.allclose(loc1, loc2)
    mask = torch.ones(16, 5, 4, dtype=torch.bool)
    _, a, _ = model.predict(obs, act, mask)
    _, b, _ = model.predict(obs, act, mask)
    assert torch.equal(a, b)
    # the mask from the tensordict wins over sampling
    td = TensorDict({"observation": obs, "action": act, "causal_mask": mask}, [16])
    assert torch.equal(model(td)["next", "observation_loc"], a)
    # an all-zero mask makes every output independent of the inputs
    zeros = torch.zeros(16, 5, 4)
    _, z, _ = model.predict(obs, act, zeros)
    delta = z - obs
    assert torch.allclose(delta, delta[:1].expand_as(delta), atol=1e-6)


def test_per_feature_encoder_masked_edge_has_zero_effect():
    torch.manual_seed(0)
    model = CADYWorldModel(*CARTPOLE, encoder="per_feature")
    mask = torch.ones(5, 4)
    mask[2, 1] = 0.0  # theta -> d x_dot removed
    mask[4, 0] = 0.0  # force -> d x removed
    x = torch.randn(5)
    jac = torch.autograd.functional.jacobian(lambda z: model.normalized_forward(z, mask)[0], x)  # [out, in]
    assert jac[1, 2] == 0.0 and jac[0, 4] == 0.0
    assert (jac.T[mask.bool()].abs() > 0).all()
    # the paper's dense encoder mixes inputs before the mask: no such guarantee
    dense = CADYWorldModel(*CARTPOLE)
    jac_dense = torch.autograd.functional.jacobian(lambda z: dense.normalized_forward(z, mask)[0], x)
    assert jac_dense[1, 2] != 0.0


def test_encoder_inputs_subset_still_predicts_all_states():
    model = CADYWorldModel.from_preset("diff_drive", ["x", "y", "theta"], ["v", "omega"])
    obs, act = torch.randn(4, 3), torch.randn(4, 2)
    shifted = obs.clone()
    shifted[:, :2] += 10.0
    mask = torch.ones(4, 5, 3)
    _, loc_a, _ = model.predict(obs, act, mask)
    _, loc_b, _ = model.predict(shifted, act, mask)
    assert loc_a.shape == (4, 3)
    assert torch.allclose(loc_a - obs, loc_b - shifted, atol=1e-5)  # translation invariant


def test_tensordict_boundary_and_root_keys_under_no_grad():
    model = CADYWorldModel(*CARTPOLE, out_keys=["observation", "observation_loc", "observation_scale"])
    td = TensorDict({"observation": torch.randn(2, 3, 4), "action": torch.randn(2, 3, 1)}, [2, 3])
    with torch.no_grad():
        out = model(td.clone())
    assert out["observation"].shape == (2, 3, 4)
    assert (out["observation_scale"] > 0).all()
    assert not torch.equal(out["observation"], td["observation"])


def test_normalizer_constant_feature_gives_no_nan():
    model = CADYWorldModel(*CARTPOLE)
    obs = torch.randn(50, 4)
    obs[:, 0] = 3.0  # never moves
    nxt = obs + 0.01
    nxt[:, 0] = 3.0
    model.fit_normalizers(obs, torch.randn(50, 1), nxt)
    assert torch.isfinite(model.predict(obs, torch.randn(50, 1))[0]).all()
    assert torch.isfinite(model.loss(obs, torch.randn(50, 1), nxt))


def test_bad_inputs_raise_clear_errors():
    model = CADYWorldModel(*CARTPOLE)
    with pytest.raises(ValueError, match="observation must end in dimension 4"):
        model.predict(torch.zeros(3, 5), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="action must end in dimension 1"):
        model.predict(torch.zeros(3, 4), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="causal mask"):
        model.predict(torch.zeros(3, 4), torch.zeros(3, 1), torch.ones(3, 4, 4))
    with pytest.raises(ValueError, match="NaN or inf"):
        model.fit_normalizers(torch.full((3, 4), float("nan")), torch.zeros(3, 1), torch.zeros(3, 4))
    with pytest.raises(KeyError, match="action"):
        model(TensorDict({"observation": torch.zeros(3, 4)}, [3]))
    other = CausalStructure.uniform(state_names=4, action_names=1)
    with pytest.raises(ValueError, match="do not match"):
        CADYWorldModel(*CARTPOLE, structure=other)
    with pytest.raises(ValueError, match="not one of the variables"):
        CADYWorldModel(*CARTPOLE, encoder_inputs=["omega"])
    with pytest.raises(ValueError, match="unknown preset"):
        CADYWorldModel.from_preset("ant", *CARTPOLE)
    with pytest.raises(ValueError, match="activation"):
        CADYWorldModel(*CARTPOLE, activation="gelu6")


# make_optimizer: the fused Adam, which writes the weights without bumping their version counters
OPTIMIZERS = {"sgd": lambda m: torch.optim.SGD(m.parameters(), lr=0.1), "make_optimizer": lambda m: make_optimizer(m, lr=0.1)}


@pytest.mark.parametrize("optimizer", list(OPTIMIZERS))
def test_inference_path_equals_training_path_and_follows_weight_updates(optimizer):
    torch.manual_seed(0)
    model = CADYWorldModel.from_preset("cartpole", *CARTPOLE)
    x, mask = torch.randn(6, 5), torch.ones(6, 5, 4)
    obs, actions = torch.randn(6, 4), torch.randn(3, 6, 1)
    with torch.no_grad():
        fast = model.normalized_forward(x, mask)  # block-diagonal decoders
        rolled = model.rollout(obs, actions, propagation="mean")  # the folded, cached step
    slow = model.normalized_forward(x, mask)  # autograd on: decoder-major batched products
    assert torch.allclose(fast[0], slow[0], atol=1e-6) and torch.allclose(fast[1], slow[1], atol=1e-6)
    step = OPTIMIZERS[optimizer](model)
    slow[0].sum().backward()
    step.step()
    with torch.no_grad():
        updated = model.normalized_forward(x, mask)
        rolled_again = model.rollout(obs, actions, propagation="mean")
    assert torch.allclose(updated[0], model.normalized_forward(x, mask)[0].detach(), atol=1e-6)
    assert not torch.allclose(updated[0], fast[0])
    reference = model.rollout(obs, actions, propagation="mean")  # autograd on: through predict, no cache
    assert torch.allclose(rolled_again, reference.detach(), atol=1e-5) and not torch.allclose(rolled_again, rolled)


@pytest.mark.parametrize("encoder", ["dense", "per_feature"])
def test_members_are_independent_copies_trained_side_by_side(encoder):
    """Member m of a K-member model computes exactly what a single model with its weights does;
    the loss is the members' mean loss; predict is their moment-matched Gaussian."""
    torch.manual_seed(0)
    k = 3
    ensemble = CADYWorldModel.from_preset("cartpole", *CARTPOLE, encoder=encoder, members=k)
    singles = [CADYWorldModel.from_preset("cartpole", *CARTPOLE, encoder=encoder) for _ in range(k)]
    assert ensemble.num_parameters() == k * singles[0].num_parameters() == k * (230 if encoder == "dense" else 210)
    d, n = 5, 4
    with torch.no_grad():
        for m, single in enumerate(singles):
            if encoder == "dense":
                single.encoder.weight.copy_(ensemble.encoder.weight[m * d:(m + 1) * d])
                single.encoder.bias.copy_(ensemble.encoder.bias[m * d:(m + 1) * d])
            else:
                single.encoder_weight.copy_(ensemble.encoder_weight[m * d:(m + 1) * d])
                single.encoder_bias.copy_(ensemble.encoder_bias[m * d:(m + 1) * d])
            for w, b, w_all, b_all in zip(single.weights, single.biases, ensemble.weights, ensemble.biases):
                w.copy_(w_all[m * n:(m + 1) * n])
                b.copy_(b_all[m * n:(m + 1) * n])
    x, mask = torch.randn(7, 5), torch.rand(7, 5, 4) < 0.5
    mean, logvar = ensemble.normalized_forward(x, mask)
    assert mean.shape == logvar.shape == (7, k, n)
    for m, single in enumerate(singles):
        ref_mean, ref_logvar = single.normalized_forward(x, mask)
        torch.testing.assert_close(mean[:, m], ref_mean)
        torch.testing.assert_close(logvar[:, m], ref_logvar)

    obs, action, nxt = torch.randn(9, 4), torch.randn(9, 1), torch.randn(9, 4)
    ones = torch.ones(9, 5, 4)
    expected = torch.stack([s.loss(obs, action, nxt, ones) for s in singles]).mean()
    torch.testing.assert_close(ensemble.loss(obs, action, nxt, ones), expected)

    with torch.no_grad():
        _, loc, scale = ensemble.predict(obs, action, ones)
        locs = torch.stack([s.predict(obs, action, ones)[1] for s in singles])
        variances = torch.stack([s.predict(obs, action, ones)[2] for s in singles]).square()
    torch.testing.assert_close(loc, locs.mean(0))
    mixture_variance = (variances + locs.square()).mean(0) - locs.mean(0).square()
    torch.testing.assert_close(scale.square(), mixture_variance, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("encoder", ["dense", "per_feature"])
def test_tsinf_members_predict_their_own_rows(encoder):
    """Under member_propagation="tsinf" row i is member i % K's prediction alone, in predict and in
    rollout (whose per-member fused path gives predict's numbers), also with fewer rows than members;
    member(m) is that member."""
    torch.manual_seed(0)
    k, states, actions = 3, *PUSHER_LIKE
    ensemble = CADYWorldModel(states, actions, hidden_sizes=(6, 6), encoder=encoder, members=k,
                              member_propagation="tsinf")
    obs, act = torch.randn(200, 20), torch.randn(200, 7)
    ensemble.fit_normalizers(obs, act, obs + 0.1 * torch.randn(200, 20))
    ensemble.structure.probs.copy_(torch.rand(27, 20))
    singles = [ensemble.member(m) for m in range(k)]
    assert all(s.members == 1 and s.num_parameters() * k == ensemble.num_parameters() for s in singles)
    with torch.no_grad():
        _, loc, scale = ensemble.predict(obs[:10], act[:10])
        for i in range(10):
            _, ref_loc, ref_scale = singles[i % k].predict(obs[i:i + 1], act[i:i + 1])
            torch.testing.assert_close(loc[i:i + 1], ref_loc)
            torch.testing.assert_close(scale[i:i + 1], ref_scale)
        plan = torch.randn(5, 10, 7)
        fast = ensemble.rollout(obs[:10], plan, propagation="mean")
    slow = ensemble.rollout(obs[:10], plan, propagation="mean").detach()  # autograd on: the predict loop
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)
    ensemble.member_propagation = "moment"
    with torch.no_grad():
        assert not torch.allclose(ensemble.rollout(obs[:10], plan, propagation="mean"), fast, atol=1e-3)
        ensemble.member_propagation = "tsinf"
        ensemble.weights[-1].add_(0.5)  # the members apart are rebuilt after a weight change
        changed = ensemble.rollout(obs[:10], plan, propagation="mean")
    torch.testing.assert_close(changed, ensemble.rollout(obs[:10], plan, propagation="mean").detach(),
                               rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        ensemble.weights[0].mul_(0.5)
    reference = ensemble.rollout(obs[:10], plan, propagation="mean").detach()
    with torch.inference_mode():  # as a planner calls it: the members apart are built there, and work
        for _ in range(2):
            torch.testing.assert_close(ensemble.rollout(obs[:10], plan, propagation="mean"), reference,
                                       rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # fewer rows than members: the members without a row roll out nothing
        few = ensemble.rollout(obs[:2], plan[:, :2], propagation="mean")
        none = ensemble.rollout(obs[:0], plan[:, :0], propagation="mean")
        for i in range(2):
            alone = ensemble.member(i).rollout(obs[i:i + 1], plan[:, i:i + 1], propagation="mean")
            torch.testing.assert_close(few[:, i:i + 1], alone)
    assert few.shape == (6, 2, 20) and none.shape == (6, 0, 20)
    with pytest.raises(IndexError, match="member index must lie in"):
        ensemble.member(3)
    with pytest.raises(ValueError, match="member_propagation must be one of"):
        ensemble.member_propagation = "ts1"


def test_members_must_be_a_positive_integer():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="members must be a positive integer"):
            CADYWorldModel(*CARTPOLE, members=bad)


PUSHER_LIKE = ([f"s{i}" for i in range(20)], [f"a{i}" for i in range(7)])  # 20 outputs: batched decoders


@pytest.mark.parametrize("preset,encoder",
                         [("cartpole", "dense"), ("cartpole", "per_feature"), ("diff_drive", "dense"),
                          ("pusher", "dense")])
def test_rollout_step_is_predict_with_constants_folded(preset, encoder):
    torch.manual_seed(0)
    variables = {"cartpole": CARTPOLE, "diff_drive": (["x", "y", "theta"], ["v", "omega"]), "pusher": PUSHER_LIKE}
    states, actions = variables[preset]
    model = CADYWorldModel.from_preset(preset, states, actions, encoder=encoder)
    n, p = len(states), len(actions)
    obs, act = torch.randn(300, n) * 3, torch.randn(300, p)
    model.fit_normalizers(obs, act, obs + 0.1 * torch.randn(300, n))
    mask = torch.rand(300, n + p, n) < 0.5
    noise = torch.randn(300, n)
    with torch.no_grad():
        _, loc, scale = model.predict(obs, act, mask)
        sample = model.rollout_step("sample")(obs, act, mask, noise, torch.empty(300, n))
        mean = model.rollout_step("mean")(obs, act, mask, None, torch.empty(300, n))
        # feature-major arguments (transposed views of [n, R] buffers, masks drawn in layout "rows"),
        # as rollout passes them, and one mask for every row
        rows_mask = model.structure.sample((300,), dtype=torch.float32, layout="rows")
        out = torch.empty(n, 300)
        feature_major = [t.T.contiguous().T for t in (obs, act, noise)]
        fm = model.rollout_step("sample")(feature_major[0], feature_major[1], rows_mask, feature_major[2], out.T)
        _, rows_loc, rows_scale = model.predict(obs, act, rows_mask.contiguous())
        one = model.rollout_step("mean")(obs, act, mask[0], None, torch.empty(300, n))
        one_loc = model.predict(obs, act, mask[:1].expand(300, n + p, n))[1]
    torch.testing.assert_close(mean, loc, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(sample, loc + scale * noise, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fm, rows_loc + rows_scale * noise, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out.T, fm)  # written into the feature-major buffer
    torch.testing.assert_close(one, one_loc, rtol=1e-5, atol=1e-5)
    # rebuilt after a weight change
    with torch.no_grad():
        model.weights[-1].add_(0.5)
        _, loc, _ = model.predict(obs, act, mask)
        stepped = model.rollout_step("mean")(obs, act, mask, None, torch.empty(300, n))
        torch.testing.assert_close(stepped, loc, rtol=1e-5, atol=1e-5)


def test_rollout_step_absent_where_it_does_not_pay():
    assert CADYWorldModel(*CARTPOLE, members=2).rollout_step() is None
    assert CADYWorldModel(12, 1).rollout_step() is not None  # many outputs: batched decoders, not block-diagonal
    with pytest.raises(ValueError, match="propagation"):
        CADYWorldModel(*CARTPOLE).rollout_step("median")


def test_masks_of_any_dtype_gate_the_latent():
    torch.manual_seed(0)
    model = CADYWorldModel.from_preset("cartpole", *CARTPOLE)
    x = torch.randn(6, 5)
    mask = model.structure.sample((6,))
    expected = model.normalized_forward(x, mask)[0]
    for dtype in (torch.float32, torch.float64, torch.uint8):
        torch.testing.assert_close(model.normalized_forward(x, mask.to(dtype))[0], expected)


@pytest.mark.parametrize("mode", ["most_likely", "expected", "full"])
def test_fixed_mask_modes_use_one_mask_everywhere(mode):
    """A fixed mask mode draws nothing: predict, rollout (fused) and the planner see the same graph."""
    torch.manual_seed(0)
    structure = CausalStructure(torch.rand(5, 4), state_names=4, action_names=1)
    model = CADYWorldModel(4, 1, structure=structure, mask_mode=mode).eval()
    gate = {"most_likely": structure.most_likely().float(), "expected": structure.probs,
            "full": torch.ones(5, 4)}[mode]
    obs, action = torch.randn(16, 4), torch.rand(16, 1)
    with torch.no_grad():
        loc = model.predict(obs, action)[1]
        torch.testing.assert_close(loc, model.predict(obs, action)[1])  # nothing drawn: deterministic
        torch.testing.assert_close(loc, model.predict(obs, action, gate.expand(16, 5, 4))[1])
        states = model.rollout(obs, action[None], propagation="mean")  # through the fused step
    torch.testing.assert_close(states[1], loc, rtol=1e-5, atol=1e-5)


def test_sample_mode_draws_a_fresh_mask_per_row_and_bad_modes_are_refused():
    model = CADYWorldModel(4, 1, structure=CausalStructure.uniform(state_names=4, action_names=1), mask_mode="sample")
    with torch.no_grad():
        loc = model.predict(torch.zeros(64, 4), torch.zeros(64, 1))[1]
    assert loc.std(0).min() > 0  # identical inputs, different masks
    with pytest.raises(ValueError, match="mask_mode must be one of"):
        model.mask_mode = "fixed"
    with pytest.raises(ValueError, match="mask_mode must be one of"):
        CADYWorldModel(4, 1, mask_mode="most likely")


def test_dropout_mode_samples_while_fitting_and_plans_with_the_most_likely_graph():
    torch.manual_seed(0)
    structure = CausalStructure(torch.rand(5, 4), state_names=4, action_names=1)
    model = CADYWorldModel(4, 1, structure=structure, mask_mode="dropout")
    obs, action = torch.zeros(64, 4), torch.zeros(64, 1)
    with torch.no_grad():
        assert model.train().drawn_mode == "sample" and model.predict(obs, action)[1].std(0).min() > 0
        model.eval()
        loc = model.predict(obs, action)[1]
        fixed = copy.deepcopy(model)
        fixed.mask_mode = "most_likely"
        torch.testing.assert_close(loc, fixed.predict(obs, action)[1], rtol=0.0, atol=0.0)
        torch.testing.assert_close(model.rollout(obs, action[None], propagation="mean")[1], loc, rtol=1e-5, atol=1e-5)
    data = TensorDict({"observation": torch.randn(64, 4), "action": torch.rand(64, 1),
                       ("next", "observation"): torch.randn(64, 4)}, batch_size=[64])
    fit_world_model(model, data, epochs=1, progress=False)
    assert not model.training and model.drawn_mode == "most_likely"  # the fit leaves it ready to plan


def _batched_rollout_is_predict_with_its_masks(monkeypatch, model, probs):
    """The batched layout's rollout against a loop over predict with the masks its bytes give."""
    n, p = model.state_dim, model.action_dim
    obs = torch.randn(256, n)
    model.fit_normalizers(obs, torch.rand(256, p) * 4 - 2, obs + 0.05 * torch.randn(256, n))
    start, actions = torch.randn(32, n) * 0.1, torch.rand(6, 32, p) * 4 - 2
    drawn, bytes_of = [], fused_module._random_bytes

    def recorded(device, generator):
        source = bytes_of(device, generator)
        return lambda count: drawn.append(source(count)) or drawn[-1]

    monkeypatch.setattr(fused_module, "_random_bytes", recorded)
    with torch.no_grad():
        assert not model._fused_step(32).blocked
        fused = model.rollout(start, actions, propagation="mean")
        index = model.encoder_index
        level = (probs[index].T.double() * 256).round()  # [n, d]
        plain = [start]
        for t in range(6):
            u = drawn[t].view(n, index.numel() + 1, 32)[:, :-1].double()  # [n, d, R]; the last row is the constant
            mask = torch.zeros(32, n + p, n)
            mask[:, index] = ((u <= level[..., None] - 129) & (level[..., None] > 0)).permute(2, 1, 0).float()
            plain.append(model.predict(plain[-1], actions[t], mask)[1])
    assert len(drawn) == 6 and fused[1:].std(1).min() > 0
    torch.testing.assert_close(fused, torch.stack(plain), rtol=1e-5, atol=1e-5)
    assert torch.full((), 1e-39).mul(1.0) != 0  # denormals are not flushed after the rollout


@pytest.mark.parametrize("encoder_inputs", [None, list(range(3, 27))])
def test_fused_rollout_of_a_many_output_model_is_predict_with_its_masks(monkeypatch, encoder_inputs):
    """Beyond BLOCK_DIAGONAL_MAX_OUTPUTS the fused rollout runs batched decoders and draws one
    step's masks at a time from random bytes: edge (i, j) is ``u <= round(256 p) - 129`` for a
    signed byte ``u``, and an edge whose ``p`` rounds to 0 is never read. A loop over predict with
    the masks those bytes give yields the same states, for p = 0, 1 and in between, and for an
    encoder that reads some inputs only. The rollout flushes denormals only while it runs."""
    torch.manual_seed(0)
    probs = torch.rand(27, 20)
    probs[:, :4], probs[:, 4:8], probs[0, 8:] = 0.0, 1.0, 0.001  # 0.001 rounds to 0 at 8 bits
    structure = CausalStructure(probs, state_names=PUSHER_LIKE[0], action_names=PUSHER_LIKE[1])
    model = CADYWorldModel.from_preset("pusher", *PUSHER_LIKE, structure=structure,
                                       encoder_inputs=encoder_inputs, mask_mode="sample").eval()
    _batched_rollout_is_predict_with_its_masks(monkeypatch, model, probs)


def test_few_outputs_on_many_rows_use_the_batched_layout(monkeypatch):
    """Beyond BLOCK_DIAGONAL_MAX_ROWS rows a few-output model's rollout and predict leave the
    block-diagonal layout (whose zero blocks cost more than launches there); the numbers stay
    predict's with the same masks, and a fixed mask mode gives predict's states exactly so."""
    monkeypatch.setattr(CADYWorldModel, "BLOCK_DIAGONAL_MAX_ROWS", 16)
    torch.manual_seed(0)
    probs = torch.rand(5, 4)
    probs[0], probs[1, :2] = 0.0, 1.0
    model = CADYWorldModel.from_preset("cartpole", 4, 1, structure=CausalStructure(probs, state_names=4,
                                                                                    action_names=1),
                                       mask_mode="sample").eval()
    with torch.no_grad():
        assert model._block_diagonal_decoders(16) is not None and model._block_diagonal_decoders(17) is None
        assert model._fused_step(16).blocked and not model._fused_step(17).blocked
    _batched_rollout_is_predict_with_its_masks(monkeypatch, model, probs)
    model.mask_mode = "most_likely"
    start, actions = torch.randn(32, 4) * 0.1, torch.rand(5, 32, 1) * 2 - 1
    with torch.no_grad():
        fused, plain = model.rollout(start, actions, propagation="mean"), [start]
        for t in range(5):
            plain.append(model.predict(plain[-1], actions[t])[1])
    torch.testing.assert_close(fused, torch.stack(plain), rtol=1e-5, atol=1e-5)


def test_many_output_masks_are_drawn_at_8_bits():
    """The rollout's per-step masks of a many-output model: p acts as round(256 p) / 256, with
    p = 0 and p = 1 exact (a p that rounds to 0 is an edge the first layer never reads)."""
    torch.manual_seed(0)
    probs = torch.tensor([0.0, 1.0, 0.5, 0.3, 0.001, 0.999, 0.02, 0.98]).repeat(27, 20)[:, :20]
    structure = CausalStructure(probs, state_names=PUSHER_LIKE[0], action_names=PUSHER_LIKE[1])
    fused = CADYWorldModel.from_preset("pusher", *PUSHER_LIKE, structure=structure).eval()._fused_step()
    rows = 20000
    draw = fused.sampled_gates(fused.workspace(rows, torch.empty(0)))
    first, gate = draw()
    frequency = gate[:, :-1].mean(-1).T  # [n + p, n]
    assert bool(gate[:, -1].eq(1).all())  # the constant row
    read = first[:, :-1, :-1].abs().sum(1).T > 0  # [n + p, n]: the first layer reads the edge
    acting = (probs.double() * 256).round() / 256
    assert torch.equal(read, acting > 0)
    torch.testing.assert_close(torch.where(read, frequency.double(), 0.0), acting, atol=0.012, rtol=0)
    assert bool(frequency[acting == 1].eq(1).all())
    before = gate.clone()
    assert draw()[1] is gate and not torch.equal(gate, before)  # a fresh draw per step, into the same buffer


def test_class_default_widths_grow_with_the_system_and_presets_keep_the_papers():
    widths = lambda m: [w.shape[-1] for w in m.weights[:-1]]  # noqa: E731
    assert widths(CADYWorldModel(4, 1)) == list(default_hidden_sizes(5, 4)) == [24, 24]
    assert widths(CADYWorldModel(12, 3)) == [56, 56]  # 2 * (15 + 12) rounded up to a multiple of 8
    assert widths(CADYWorldModel(3, 2, encoder_inputs=[2, 3, 4])) == list(default_hidden_sizes(3, 3))
    assert widths(CADYWorldModel(4, 1, hidden_sizes=(3, 3, 3))) == [3, 3, 3]
    assert widths(CADYWorldModel.from_preset("cartpole", *CARTPOLE)) == [3, 3, 3]
    assert default_hidden_sizes(1, 1) == (16, 16) and default_hidden_sizes(400, 300) == (256, 256)
