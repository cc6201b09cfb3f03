import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_cady.causal import (
    CausalStructure,
    edge_probabilities,
    estimate_causal_structure,
    integrated_gradients,
    quadrature,
)
from torchrl_cady.world_models import CADYWorldModel, fit_world_model


def small_net(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 3))


@pytest.mark.parametrize("method", ["gausslegendre", "riemann_trapezoid", "riemann_middle"])
def test_quadrature_integrates_polynomials(method):
    alphas, weights = quadrature(64, method)
    assert torch.isclose(weights.sum(), torch.tensor(1.0))
    assert torch.isclose((weights * alphas**2).sum(), torch.tensor(1 / 3), atol=1e-3)


def test_completeness():
    net = small_net()
    x = torch.randn(10, 4)
    ig = integrated_gradients(net, x, steps=64)
    assert ig.shape == (10, 4, 3)
    expected = net(x) - net(torch.zeros(1, 4))
    assert torch.allclose(ig.sum(1), expected, atol=1e-4)


def test_agrees_with_captum():
    captum = pytest.importorskip("captum.attr")
    net = small_net(1)
    x = torch.randn(6, 4)
    ours = integrated_gradients(net, x, steps=50, method="gausslegendre")
    ig = captum.IntegratedGradients(net)
    for j in range(3):
        theirs = ig.attribute(x, baselines=torch.zeros_like(x), target=j, n_steps=50, method="gausslegendre")
        assert torch.allclose(ours[:, :, j], theirs, atol=1e-5)


def test_edge_probabilities_exact():
    attr = torch.tensor([[27.0, 0.0, 0.0], [1.0, 8.0, 0.0], [0.0, 1.0, 0.0]])
    p = edge_probabilities(attr, rho_min=0.02)
    expected = torch.tensor([[0.98, 0.02, 0.02], [1 / 3, 0.98, 0.02], [0.02, 0.5, 0.02]])
    assert torch.allclose(p, expected, atol=1e-6)  # the all-zero column gets rho_min, not NaN
    assert torch.allclose(edge_probabilities(attr, smoothing="none")[1, 0], torch.tensor(1 / 27))


@pytest.mark.parametrize("rho_min", [0.0, 0.5, -1.0, 0.7])
def test_rho_min_outside_open_interval(rho_min):
    with pytest.raises(ValueError, match="rho_min"):
        edge_probabilities(torch.ones(3, 2), rho_min=rho_min)


def test_bad_attributions():
    with pytest.raises(ValueError, match="NaN"):
        edge_probabilities(torch.tensor([[float("inf"), 1.0]]))
    with pytest.raises(ValueError, match="x must be"):
        integrated_gradients(small_net(), torch.randn(4))


def test_planted_sparse_system_recovered():
    """A linear system with 5 true edges of 15: every edge must rank above every non-edge."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    truth = torch.zeros(5, 3, dtype=torch.bool)
    for i, j in [(1, 0), (0, 1), (3, 1), (2, 2), (4, 2)]:
        truth[i, j] = True
    weights = truth.float() * torch.tensor(
        [[0.0, 0.3, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, -0.25], [0.0, 0.4, 0.0], [0.0, 0.0, 0.3]]
    )
    obs = torch.randn(1500, 3, generator=g)
    act = torch.randn(1500, 2, generator=g)
    nxt = obs + torch.cat([obs, act], -1) @ weights + 0.005 * torch.randn(1500, 3, generator=g)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [1500])
    names = dict(state_names=["a", "b", "c"], action_names=["u", "w"])
    fc = CADYWorldModel(names["state_names"], names["action_names"], hidden_sizes=(8, 8),
                        structure=CausalStructure.full(**names))
    fit_world_model(fc, data, epochs=15, batch_size=32, progress=False, generator=g)
    s = estimate_causal_structure(fc, obs, act, generator=g)
    assert s.auroc(truth) == 1.0
    assert s.shd(truth) == 0


def test_contribution_model_must_be_fully_wired():
    model = CADYWorldModel(2, 1)  # p = 0.5
    with pytest.raises(ValueError, match="fully wired"):
        estimate_causal_structure(model, torch.zeros(4, 2), torch.zeros(4, 1))
    with pytest.raises(ValueError, match="rho_min"):
        estimate_causal_structure(model, torch.zeros(4, 2), torch.zeros(4, 1), rho_min=0.6)


def test_members_average_attributions_of_their_mean_prediction():
    """With K members, p comes from IG of the members' mean; IG is linear in the function, so it
    equals the mean of the members' signed attributions."""
    torch.manual_seed(0)
    names = dict(state_names=["a", "b"], action_names=["u"])
    fc = CADYWorldModel(*names.values(), hidden_sizes=(4,), members=3, structure=CausalStructure.full(**names))
    x = torch.randn(20, 3)
    ones = torch.ones(5, 3, 2)
    per_member = [
        integrated_gradients(lambda z, m=m: fc.normalized_forward(z, ones[:1].expand(z.shape[0], 3, 2))[0][:, m], x)
        for m in range(3)
    ]
    expected = edge_probabilities(torch.stack(per_member).mean(0).abs().mean(0))
    s = estimate_causal_structure(fc, x[:, :2], x[:, 2:], max_samples=None)  # unit normalisers: x is the input
    torch.testing.assert_close(s.probs, expected)
