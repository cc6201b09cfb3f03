"""``fit_cady``: the two-phase procedure, and f^D's own fit settings."""
import torch
from tensordict import TensorDict

from torchrl_cady import fit_cady
from torchrl_cady.causal import CausalStructure, estimate_causal_structure
from torchrl_cady.world_models import CADYWorldModel, fit_world_model

NAMES = dict(state_names=["x", "v"], action_names=["u"])


def _data(rows: int = 256) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs, act = torch.rand(rows, 2, generator=g) * 2 - 1, torch.rand(rows, 1, generator=g) * 2 - 1
    delta = torch.stack([0.1 * obs[:, 1], 0.2 * act[:, 0]], -1)  # x <- v, v <- u
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): obs + delta}, [rows])


def test_dynamics_fit_overrides_the_shared_settings_for_f_d_only():
    torch.manual_seed(0)
    f_c = CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES), hidden_sizes=(8,))
    f_d = CADYWorldModel(**NAMES, hidden_sizes=(8,))
    result = fit_cady(f_c, f_d, _data(), fit=dict(epochs=3, weight_decay=1e-3, tol=0.0),
                      dynamics_fit=dict(epochs=2, weight_decay=0.0), estimate=dict(max_samples=64, steps=4),
                      generator=torch.Generator().manual_seed(0))
    assert (result.contribution.epochs, result.dynamics.epochs) == (3, 2)
    assert result.contribution.optimizer.param_groups[0]["weight_decay"] == 1e-3
    assert result.dynamics.optimizer.param_groups[0]["weight_decay"] == 0.0
    assert torch.equal(f_d.structure.probs, result.structure.probs)


def test_coupled_weight_decay_collapses_a_decoder_that_reads_nothing():
    """Why f^D gets its own weight decay: Adam's L2 is part of the gradient that Adam normalises,
    so a weight with no data gradient moves by about ``lr`` a step towards 0. Output ``x``'s
    decoder here reads no latent (every edge into it absent), as f^D's decoders nearly do for
    the edges an estimate drops: with weight decay its first layer collapses, without it stays."""
    probs = torch.tensor([[0.0, 1.0], [0.0, 0.0], [0.0, 1.0]])  # nothing reaches x; x, u reach v
    weights = {}
    for decay in (1e-3, 0.0):
        torch.manual_seed(0)
        f_d = CADYWorldModel(**NAMES, structure=CausalStructure(probs, **NAMES), hidden_sizes=(8,),
                             mask_mode="most_likely")
        before = f_d.weights[0][0].detach().clone()  # x's decoder, first layer
        fit_world_model(f_d, _data(), epochs=8, batch_size=8, lr=3e-3, lr_schedule="constant", weight_decay=decay,
                        tol=0.0, progress=False, generator=torch.Generator().manual_seed(0))
        weights[decay] = (before, f_d.weights[0][0].detach())
    before, after = weights[1e-3]
    assert after.abs().max() < 0.15 * before.abs().max()  # collapsing: 256 steps of about lr each (0.55 -> 0.06)
    before, after = weights[0.0]
    assert torch.equal(after, before)  # no data gradient and no decay: untouched


def test_the_estimate_attributes_the_given_transitions():
    data = _data()
    calm = data[128:].clone()
    calm["observation"][:, 1] *= 0.01  # v barely moves in these: its edge gets little credit there
    calm["next", "observation"] = calm["observation"] + torch.stack(
        [0.1 * calm["observation"][:, 1], 0.2 * calm["action"][:, 0]], -1)
    torch.manual_seed(0)
    f_c = CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES), hidden_sizes=(8,))
    estimate = dict(max_samples=None, steps=4)
    result = fit_cady(f_c, None, data, fit=dict(epochs=2, tol=0.0), estimate=estimate, attribute=calm,
                      generator=torch.Generator().manual_seed(0))
    assert torch.equal(result.structure.probs, estimate_causal_structure(f_c, calm, **estimate).probs)
    assert not torch.equal(result.structure.probs, estimate_causal_structure(f_c, data, **estimate).probs)


def test_fit_cady_fits_a_shadowed_contribution_model_on_shadowed_data():
    """``estimator="shadow"``: f^C (built over the shadow names) is fitted on ``with_shadow_inputs``
    of the data, the structure handed to f^D is over the real variables and finds x <- v, v <- u."""
    import pytest

    from torchrl_cady.causal import shadow_names

    shadowed = dict(NAMES, action_names=["u", *shadow_names(**NAMES)])
    torch.manual_seed(0)
    f_c = CADYWorldModel(**shadowed, structure=CausalStructure.full(**shadowed), hidden_sizes=(16, 16))
    f_d = CADYWorldModel(**NAMES, hidden_sizes=(8,))
    result = fit_cady(f_c, f_d, _data(1024), fit=dict(epochs=16, batch_size=32),
                      estimate=dict(estimator="shadow", max_samples=256, steps=8),
                      generator=torch.Generator().manual_seed(0))
    assert result.structure.action_names == ("u",) and torch.equal(f_d.structure.probs, result.structure.probs)
    assert ((result.structure.probs > 0.5) == torch.tensor([[False, False], [True, False], [False, True]])).all()
    plain = CADYWorldModel(**NAMES, structure=CausalStructure.full(**NAMES), hidden_sizes=(8,))
    with pytest.raises(ValueError, match="shadow inputs"):
        fit_cady(plain, None, _data(), fit=dict(epochs=1), estimate=dict(estimator="shadow"))
