import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torch import nn

from torchrl_cady.causal import (
    CausalStructure,
    attributions_and_null,
    detection_probabilities,
    edge_probabilities,
    estimate_causal_structure,
    integrated_gradients,
    quadrature,
    shadow_names,
    with_shadow_inputs,
)
from torchrl_cady.world_models import CADYWorldModel, default_hidden_sizes, fit_world_model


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
    s = estimate_causal_structure(fc, x[:, :2], x[:, 2:], max_samples=None, estimator="paper")  # unit normalisers
    torch.testing.assert_close(s.probs, expected)


def synthetic_fit(name="linear4", transitions=2000, epochs=32, seed=0):
    """f^C fitted on a synthetic system of ``torchrl_cady.testing`` (known graph, minor edges)."""
    from torchrl_cady.testing import SYSTEMS

    system = SYSTEMS[name]
    g = torch.Generator().manual_seed(seed)
    data = system.transitions(transitions, generator=g)
    names = dict(state_names=system.state_names, action_names=system.action_names)
    torch.manual_seed(seed)
    fc = CADYWorldModel(**names, structure=CausalStructure.full(**names))  # class-default widths
    fit_world_model(fc, data, epochs=epochs, batch_size=32, progress=False, generator=g)
    return system, fc, data


def test_noise_floor_finds_a_weak_but_real_edge_that_the_paper_map_halves(seed=0):
    """On linear4, the minor edge s0 -> d s1 is ~8x weaker than d s1's other parents but far above
    the fit's noise: noise_floor gives it 1 - rho_min and non-edges rho_min; the paper's map, which
    divides by the column's strongest parent, gives it a middling p. (Seeds 0-3 measured with the
    fused Adam of ``fit_world_model``: minor edge 0.97-0.98 against the paper's 0.51-0.52, every
    edge >= 0.968, non-edge mean <= 0.052.) 32 epochs, because noise_floor divides by f^C's
    predicted std, which is still settling after 16: there seed 0's std of d s1 was 0.038 with
    the fused Adam and 0.016 with the default one (same fit up to rounding), and the minor edge's
    p 0.84 against 0.97; after 32 both are 0.010-0.012 and p 0.98."""
    system, fc, data = synthetic_fit(seed=seed)
    (i, j), = system.minor_edges
    kw = dict(max_samples=500, steps=16)
    noise = estimate_causal_structure(fc, data, estimator="noise_floor", generator=torch.Generator().manual_seed(0), **kw)
    paper = estimate_causal_structure(fc, data, estimator="paper", generator=torch.Generator().manual_seed(0), **kw)
    truth = system.graph
    assert noise.probs[i, j] >= 0.9 and paper.probs[i, j] < 0.75
    assert noise.probs[truth].min() >= 0.9
    assert noise.probs[~truth].mean() <= 0.1
    assert noise.shd(truth) == 0 and noise.auroc(truth) == 1.0


def test_the_paper_estimator_is_the_default_and_unchanged():
    """``estimator="paper"`` (the default) is exactly IG -> mean |IG| -> edge_probabilities, bit for
    bit; ``"noise_floor"`` differs."""
    torch.manual_seed(0)
    names = dict(state_names=["a", "b"], action_names=["u"])
    fc = CADYWorldModel(*names.values(), hidden_sizes=(4,), structure=CausalStructure.full(**names))
    obs, act = torch.randn(50, 2), torch.randn(50, 1)
    default = estimate_causal_structure(fc, obs, act, max_samples=None)
    noise = estimate_causal_structure(fc, obs, act, max_samples=None, estimator="noise_floor")
    paper = estimate_causal_structure(fc, obs, act, max_samples=None, estimator="paper")
    expected = edge_probabilities(integrated_gradients(fc.attributed_mean, fc.inputs(obs, act)).abs().mean(0))
    assert torch.equal(paper.probs, expected) and torch.equal(default.probs, paper.probs)
    assert not torch.equal(default.probs, noise.probs)
    with pytest.raises(ValueError, match="estimator"):
        estimate_causal_structure(fc, obs, act, estimator="bogus")



def test_attributions_and_null_are_what_each_estimator_maps():
    """``attributions_and_null`` returns what ``estimate_causal_structure`` maps to p: the real
    inputs' mean |IG|, and per output no null (``paper``), f^C's predictive std (``noise_floor``) or
    the strongest shadow's attribution (``shadow``, drawn with the same generator)."""
    from torchrl_cady.causal.probabilities import SHADOW_SHARPNESS, SHADOW_THRESHOLD

    torch.manual_seed(0)
    names = dict(state_names=["a", "b"], action_names=["u"])
    fc = CADYWorldModel(*names.values(), hidden_sizes=(4,), structure=CausalStructure.full(**names))
    obs, act = torch.randn(50, 2), torch.randn(50, 1)
    ig = integrated_gradients(fc.attributed_mean, fc.inputs(obs, act)).abs().mean(0)
    a, null, actions = attributions_and_null(fc, obs, act)
    assert torch.equal(a, ig) and null is None and actions == ("u",)
    a, null, _ = attributions_and_null(fc, obs, act, estimator="noise_floor")
    assert torch.equal(a, ig) and null.shape == (2,) and bool((null > 0).all())
    assert torch.equal(detection_probabilities(a, null),
                       estimate_causal_structure(fc, obs, act, estimator="noise_floor").probs)

    shadowed = dict(state_names=["a", "b"], action_names=("u", *shadow_names(["a", "b"], ["u"], 2)))
    fs = CADYWorldModel(*shadowed.values(), hidden_sizes=(4,), structure=CausalStructure.full(**shadowed))
    a, null, actions = attributions_and_null(fs, obs, act, estimator="shadow", generator=torch.Generator().manual_seed(1))
    assert a.shape == (3, 2) and actions == ("u",)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs}, [50])
    full = with_shadow_inputs(data, copies=2, generator=torch.Generator().manual_seed(1))["action"]
    every = integrated_gradients(fs.attributed_mean, fs.inputs(obs, full)).abs().mean(0)
    assert torch.equal(a, every[:3]) and torch.equal(null, every[3:].amax(0))
    p = estimate_causal_structure(fs, obs, act, estimator="shadow", generator=torch.Generator().manual_seed(1))
    assert torch.equal(p.probs, detection_probabilities(a, null, threshold=SHADOW_THRESHOLD, sharpness=SHADOW_SHARPNESS))
    with pytest.raises(ValueError, match="estimator"):
        attributions_and_null(fc, obs, act, estimator="bogus")

def test_detection_probabilities_ignore_the_other_parents():
    """p depends on an edge's attribution over its output's noise only: r = 1 gives 0.5, r = 7 gives
    0.98, and making another parent 1000x stronger changes nothing (the paper's map would)."""
    a = torch.tensor([[1.0, 0.7], [0.1, 7.0]])
    p = detection_probabilities(a, torch.tensor([1.0, 1.0]))
    torch.testing.assert_close(p, torch.tensor([[0.5, 0.49 / 1.49], [0.02, 0.98]]))
    stronger = detection_probabilities(a * torch.tensor([[1000.0, 1.0], [1.0, 1.0]]), torch.tensor([1.0, 1.0]))
    assert torch.equal(stronger[1:], p[1:]) and stronger[0, 0] == 0.98
    with pytest.raises(ValueError, match="noise"):
        detection_probabilities(a, torch.tensor([1.0, 0.0]))


def shadow_fit(name="linear4", transitions=2000, epochs=32, seed=0, copies=3):
    """f^C fitted with ``copies`` shadow inputs on a synthetic system, with the widths the plain
    class default gives that system (more inputs would widen it)."""
    from torchrl_cady.testing import SYSTEMS

    system = SYSTEMS[name]
    g = torch.Generator().manual_seed(seed)
    data = system.transitions(transitions, generator=g)
    states, actions = system.state_names, system.action_names
    names = dict(state_names=states, action_names=(*actions, *shadow_names(states, actions, copies)))
    torch.manual_seed(seed)
    widths = default_hidden_sizes(len(states) + len(actions), len(states))
    fc = CADYWorldModel(**names, structure=CausalStructure.full(**names), hidden_sizes=widths)
    fit_world_model(fc, with_shadow_inputs(data, copies=copies, generator=g), epochs=epochs, batch_size=32,
                    progress=False, generator=g)
    return system, fc, data


def test_shadow_inputs_are_other_transitions_rows():
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(40, 3, generator=g), torch.randn(40, 2, generator=g)
    data = TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + 1}, [40])
    out = with_shadow_inputs(data, copies=2, generator=g)
    assert torch.equal(out["observation"], obs) and torch.equal(out["next", "observation"], obs + 1)
    assert out["action"].shape == (40, 2 + 2 * 5) and torch.equal(out["action"][:, :2], act)
    source = torch.cat([obs, act], -1)
    for block in out["action"][:, 2:].split(5, -1):  # each copy: every row is another transition's whole row
        match = (block.unsqueeze(1) == source.unsqueeze(0)).all(-1)  # [shadow row, source row]
        assert torch.equal(match.sum(0), torch.ones(40, dtype=torch.long))  # a permutation of the rows
        assert torch.equal(match.sum(1), torch.ones(40, dtype=torch.long))
        assert not torch.equal(block, source)  # in another order
    assert len(shadow_names(["a", "b", "c"], ["u", "w"], copies=2)) == 10
    with pytest.raises(ValueError, match="copies"):
        with_shadow_inputs(data, copies=0)
    with pytest.raises(KeyError, match="next"):
        with_shadow_inputs(data.exclude("next"))


@pytest.mark.parametrize("seed", [0, 1])
def test_shadow_estimator_is_calibrated_where_the_paper_map_is_not(seed):
    """On linear4 the minor edge s0 -> d s1 (8x weaker than d s1's other parents) clears the
    strongest shadow by far: every true edge >= 0.9, non-edges <= 0.1 on average, the exact graph.
    (Seeds 0-3 measured: every edge >= 0.972, non-edge mean 0.025, 0.020, 0.021, 0.064.)"""
    system, fc, data = shadow_fit(seed=seed)
    p = estimate_causal_structure(fc, data, estimator="shadow", max_samples=500, steps=16,
                                  generator=torch.Generator().manual_seed(0))
    truth = system.graph
    assert p.probs.shape == truth.shape and p.action_names == system.action_names
    assert p.probs[truth].min() >= 0.9 and p.probs[~truth].mean() <= 0.1
    assert p.shd(truth) == 0


def test_shadow_estimator_on_collinear_cartpole_data(seed=0):
    """Cartpole's random-action transitions have x_dot and theta_dot correlated at about -0.9, so a
    fit can put cancelling weights on the pair; shadows that are whole rows of other transitions
    have such a pair too. Every edge stronger than a tenth of its output's main parent gets
    >= 0.9 (``structure_quality.py strength``; theta -> d x_dot, 1% of the force's effect, is not
    asked for) and no non-edge > 0.5 (seeds 0-5 of this fit: non-edge mean 0.022-0.083)."""
    from torchrl_cady.envs import get_task

    task = get_task("cartpole")
    torch.manual_seed(seed)
    td = task.make_env(seed=seed).rollout(2000, break_when_any_done=False)
    data = TensorDict({"observation": td["observation"], "action": td["action"],
                       ("next", "observation"): td["next", "observation"]}, [2000])
    states, actions = task.state_names, task.action_names
    names = dict(state_names=states, action_names=(*actions, *shadow_names(states, actions)))
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    fc = CADYWorldModel(**names, structure=CausalStructure.full(**names), hidden_sizes=(24, 24))
    fit_world_model(fc, with_shadow_inputs(data, generator=g), epochs=64, batch_size=32, tol=0.0,
                    progress=False, generator=g)
    p = estimate_causal_structure(fc, data, estimator="shadow", generator=g).probs
    truth = task.true_graph()
    strong = truth.clone()
    for i, j in (*task.weak_edges, (2, 1)):  # the weak edges and theta -> d x_dot
        strong[i, j] = False
    assert p[strong].min() >= 0.9
    assert p[~truth].max() < 0.5 and p[~truth].mean() <= 0.1


def test_shadow_estimator_needs_a_model_fitted_with_shadows():
    torch.manual_seed(0)
    names = dict(state_names=["a", "b"], action_names=["u"])
    fc = CADYWorldModel(**names, hidden_sizes=(4,), structure=CausalStructure.full(**names))
    obs, act = torch.randn(50, 2), torch.randn(50, 1)
    with pytest.raises(ValueError, match="shadow inputs"):
        estimate_causal_structure(fc, obs, act, estimator="shadow")
    shadowed = dict(names, action_names=["u", *shadow_names(["a", "b"], ["u"], copies=1)])
    fc = CADYWorldModel(**shadowed, hidden_sizes=(4,), structure=CausalStructure.full(**shadowed))
    p = estimate_causal_structure(fc, obs, act, estimator="shadow", max_samples=None)
    assert p.probs.shape == (3, 2) and p.action_names == ("u",)
    with pytest.raises(ValueError, match="columns"):
        estimate_causal_structure(fc, obs, torch.randn(50, 2), estimator="shadow")


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 4), p=st.integers(0, 3), copies=st.integers(1, 4))
def test_shadow_names_are_read_back_from_any_model(n, p, copies):
    from torchrl_cady.causal.shadows import _shadow_split

    states, actions = [f"s{i}" for i in range(n)], [f"a{i}" for i in range(p)]
    structure = CausalStructure.full(state_names=states, action_names=[*actions, *shadow_names(states, actions, copies)])
    assert _shadow_split(structure) == (tuple(actions), copies)
