import pytest
import torch

from torchrl_cady.causal import CausalStructure, auroc

NAMES = dict(state_names=["x", "v"], action_names=["u"])


def test_sample_shape_and_frequency():
    torch.manual_seed(0)
    probs = torch.tensor([[0.0, 1.0], [0.25, 0.5], [0.75, 0.1]])
    s = CausalStructure(probs, **NAMES)
    masks = s.sample((20000,))
    assert masks.shape == (20000, 3, 2) and masks.dtype == torch.bool
    assert torch.allclose(masks.float().mean(0), probs, atol=0.015)
    assert s.sample((5, 7)).shape == (5, 7, 3, 2)
    # a floating dtype: 0/1 values of that dtype (in float32, the very draws of the bool masks)
    g = torch.Generator().manual_seed(3)
    as_bool = s.sample((50,), generator=g)
    g.manual_seed(3)
    assert torch.equal(s.sample((50,), generator=g, dtype=torch.float32), as_bool.float())
    as_double = s.sample((20000,), dtype=torch.float64)
    assert as_double.dtype == torch.float64 and set(as_double.unique().tolist()) == {0.0, 1.0}
    assert torch.allclose(as_double.mean(0), probs.double(), atol=0.015)
    with pytest.raises(ValueError, match="bool or floating point"):
        s.sample((2,), dtype=torch.int64)
    assert bool(masks[:, 0, 1].all()) and not bool(masks[:, 0, 0].any())  # p = 1 and p = 0 exactly


def test_sample_rows_layout_and_edge_resolution():
    """layout="rows" changes the memory order only; edges are drawn at 16-bit resolution, so p = 0
    and p = 1 stay exact and a p just above 0 still shows up at its rate."""
    torch.manual_seed(0)
    probs = torch.tensor([[0.0, 1.0], [0.25, 0.5], [0.75, 0.001]])
    s = CausalStructure(probs, **NAMES)
    masks = s.sample((4, 50000), dtype=torch.float32, layout="rows")
    assert masks.shape == (4, 50000, 3, 2)
    assert masks.permute(0, 3, 2, 1).is_contiguous()  # [4, n, n + p, rows] in memory: rows innermost
    assert torch.allclose(masks.mean((0, 1)), probs, atol=0.01)
    assert bool(masks[..., 0, 1].eq(1).all()) and bool(masks[..., 0, 0].eq(0).all())
    assert 100 < masks[..., 2, 1].sum() < 300  # 0.001 * 200,000 = 200 expected
    g = torch.Generator().manual_seed(5)
    rows = s.sample((6, 7), generator=g, layout="rows")
    g.manual_seed(5)
    assert torch.equal(s.sample((6, 7), generator=g, layout="rows", dtype=torch.float64), rows.double())
    with pytest.raises(ValueError, match="layout"):
        s.sample((2,), layout="columns")
    assert s.sample((0, 4)).shape == (0, 4, 3, 2) and s.sample((4, 0), layout="rows").shape == (4, 0, 3, 2)
    g.manual_seed(5)
    out = torch.empty(2, 3, 7).permute(2, 1, 0)  # [7, 3, 2], rows innermost
    drawn = s.sample((7,), generator=g, dtype=torch.float32, layout="rows", out=out)
    g.manual_seed(5)
    assert drawn.data_ptr() == out.data_ptr()
    assert torch.equal(out, s.sample((7,), generator=g, dtype=torch.float32, layout="rows"))
    with pytest.raises(ValueError, match="out must be"):
        s.sample((7,), layout="rows", out=torch.empty(7, 3, 2, dtype=torch.bool))  # contiguous: not the rows layout
    s.set_probs(1.0 - probs)  # the cached thresholds follow the new probabilities
    assert torch.allclose(s.sample((20000,)).float().mean(0), 1.0 - probs, atol=0.015)


def test_constructors_and_most_likely():
    assert CausalStructure.uniform(**NAMES).probs.eq(0.5).all()
    assert CausalStructure.full(**NAMES).probs.eq(1.0).all()
    truth = torch.tensor([[False, True], [True, False], [False, True]])
    s = CausalStructure.from_adjacency(truth, **NAMES)
    assert torch.equal(s.most_likely(), truth)
    assert CausalStructure.uniform(**NAMES).most_likely().sum() == 0


def test_metrics_against_truth():
    truth = torch.tensor([[True, False], [False, True], [False, False]])
    s = CausalStructure(torch.tensor([[0.9, 0.2], [0.6, 0.7], [0.1, 0.4]]), **NAMES)
    # positives 0.9, 0.7; negatives 0.2, 0.6, 0.1, 0.4: 0.7 < 0.6 fails nowhere -> 8/8
    assert s.auroc(truth) == 1.0
    assert s.shd(truth) == 1  # the 0.6 edge is a false positive
    assert s.precision_recall(truth) == (2 / 3, 1.0)
    subset = torch.tensor([[True, False], [True, True], [False, False]])
    assert s.auroc(truth, subset) == 1.0
    assert auroc(torch.tensor([0.5, 0.5]), torch.tensor([True, False])) == 0.5
    flipped = CausalStructure(1 - s.probs, **NAMES)
    assert flipped.auroc(truth) == 0.0


def test_state_dict_roundtrip_and_repr(tmp_path):
    s = CausalStructure(torch.tensor([[0.9, 0.2], [0.6, 0.7], [0.1, 0.4]]), **NAMES)
    t = CausalStructure.uniform(**NAMES)
    t.load_state_dict(s.state_dict())
    assert torch.equal(t.probs, s.probs)
    other = CausalStructure.uniform(state_names=["a", "b"], action_names=["u"])
    with pytest.raises(ValueError, match="names"):
        other.load_state_dict(s.state_dict())
    text = repr(s)
    assert "x_dot" not in text and "dv" in text and "u " in text and "0.900" in text
    path = tmp_path / "p.png"
    s.plot(path, truth=s.most_likely())
    assert path.stat().st_size > 1000


@pytest.mark.parametrize(
    "probs, match",
    [
        (torch.full((3, 2), 1.5), r"\[0, 1\]"),
        (torch.full((3, 2), -0.1), r"\[0, 1\]"),
        (torch.tensor([[float("nan"), 0.5], [0.5, 0.5], [0.5, 0.5]]), "NaN"),
        (torch.full((2, 2), 0.5), "shape"),
        (torch.full((3,), 0.5), "shape"),
    ],
)
def test_rejects_bad_probabilities(probs, match):
    with pytest.raises(ValueError, match=match):
        CausalStructure(probs, **NAMES)


def test_rejects_bad_names_and_truth():
    with pytest.raises(ValueError, match="unique"):
        CausalStructure.uniform(state_names=["x", "x"], action_names=["u"])
    s = CausalStructure.uniform(**NAMES)
    with pytest.raises(ValueError, match="truth has shape"):
        s.auroc(torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="shape"):
        s.set_probs(torch.zeros(4, 2))
