import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_cady.causal import CausalStructure
from torchrl_cady.world_models import CADYWorldModel, GaussianNLLLoss, fit_world_model, make_optimizer
from torchrl_cady.world_models.training import PATIENCE


def linear_data(n=800, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, act = torch.randn(n, 2, generator=g), torch.randn(n, 1, generator=g)
    nxt = obs + 0.1 * torch.stack([obs[:, 1], act[:, 0]], -1)
    return TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [n])


def test_it_learns_and_warm_starts():
    torch.manual_seed(0)
    data = linear_data()
    model = CADYWorldModel(2, 1, hidden_sizes=(8, 8), structure=CausalStructure.full(state_names=2, action_names=1))
    g = torch.Generator().manual_seed(0)
    first = fit_world_model(model, data, epochs=5, batch_size=16, val_fraction=0.2, progress=False, generator=g)
    assert first.train_losses[-1] < first.train_losses[0]
    with torch.no_grad():
        _, loc, _ = model.predict(data["observation"], data["action"])
    target_var = (data["next", "observation"] - data["observation"]).var(0).sum()
    mse = (loc - data["next", "observation"]).pow(2).mean(0).sum()
    assert mse < 0.05 * target_var
    again = fit_world_model(model, data, epochs=2, batch_size=16, optimizer=first.optimizer, val_fraction=0.2,
                            progress=False, generator=g)
    assert again.train_losses[0] < first.train_losses[0]
    assert again.val_loss is not None


def test_fit_from_replay_buffer_and_loss_module():
    data = linear_data(64)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(data)
    model = CADYWorldModel(2, 1)
    result = fit_world_model(model, rb, epochs=2, progress=False)
    assert result.epochs == 2
    loss = GaussianNLLLoss(model)(data)["loss_nll"]
    assert loss.shape == () and torch.isfinite(loss)


def test_early_stopping_on_tolerance():
    # tol=1e9: every epoch's change is below it; the first comparison is after epoch 2
    result = fit_world_model(CADYWorldModel(2, 1), linear_data(64), epochs=50, tol=1e9, patience=1, progress=False)
    assert result.epochs == 2  # patience 1: the paper's rule, the first small change stops


@pytest.mark.parametrize("patience", [2, PATIENCE])
def test_patience_needs_that_many_small_changes_in_a_row(patience):
    result = fit_world_model(CADYWorldModel(2, 1), linear_data(64), epochs=50, tol=1e9, patience=patience,
                             progress=False)
    assert result.epochs == patience + 1
    default = fit_world_model(CADYWorldModel(2, 1), linear_data(64), epochs=50, tol=1e9, progress=False)
    assert default.epochs == PATIENCE + 1
    never = fit_world_model(CADYWorldModel(2, 1), linear_data(64), epochs=4, tol=0.0, patience=1, progress=False)
    assert never.epochs == 4  # tol 0: no change is ever below it


def test_patience_must_be_a_positive_integer():
    for patience in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="patience"):
            fit_world_model(CADYWorldModel(2, 1), linear_data(8), epochs=1, patience=patience, progress=False)


def test_bad_data():
    data = linear_data(16)
    data["action"][3] = float("nan")
    with pytest.raises(ValueError, match=r"^1 of 16 transitions hold NaN or inf values, the first at index 3 \(action a0\)"):
        fit_world_model(CADYWorldModel(2, 1), data, progress=False)
    with pytest.raises(KeyError, match="next"):
        fit_world_model(CADYWorldModel(2, 1), linear_data(8).exclude("next"), progress=False)
    with pytest.raises(ValueError, match="val_fraction"):
        fit_world_model(CADYWorldModel(2, 1), linear_data(8), val_fraction=1.0, progress=False)
    with pytest.raises(ValueError, match="empty"):
        fit_world_model(CADYWorldModel(2, 1), TensorDictReplayBuffer(storage=LazyTensorStorage(4)), progress=False)


def _recorded_lrs(optimizer) -> list:
    """The learning rate of every optimiser step from now on (a step pre-hook)."""
    lrs = []
    optimizer.register_step_pre_hook(lambda opt, args, kwargs: lrs.append(opt.param_groups[0]["lr"]))
    return lrs


def test_cosine_schedule_decays_each_epoch_and_hands_the_rate_back():
    model = CADYWorldModel(2, 1, hidden_sizes=(8,))
    optimizer = make_optimizer(model, lr=2e-3)
    lrs = _recorded_lrs(optimizer)
    epochs, steps = 4, 64 // 16
    fit_world_model(model, linear_data(64), epochs=epochs, batch_size=16, tol=0.0, lr_schedule="cosine",
                    optimizer=optimizer, progress=False)
    expected = [2e-3 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * e / epochs))) for e in range(epochs)]
    assert lrs == pytest.approx([lr for lr in expected for _ in range(steps)], rel=1e-12)
    assert optimizer.param_groups[0]["lr"] == 2e-3  # a warm-started refit decays from the same rate
    fit_world_model(model, linear_data(64), epochs=2, batch_size=64, tol=0.0, lr_schedule="constant",
                    optimizer=optimizer, progress=False)
    assert lrs[-2:] == [2e-3, 2e-3]  # "constant": the optimiser's own rate throughout
    fit_world_model(model, linear_data(64), epochs=2, batch_size=64, tol=0.0, optimizer=optimizer, progress=False)
    assert lrs[-2:] == pytest.approx([2e-3, 2e-3 * 0.505])  # the default decays (halfway down at epoch 1 of 2)


def test_cosine_schedule_restores_the_rate_when_the_fit_is_interrupted():
    model = CADYWorldModel(2, 1, hidden_sizes=(8,))
    optimizer = make_optimizer(model, lr=1e-3)
    lrs = _recorded_lrs(optimizer)

    def interrupt(opt, args, kwargs):
        if len(lrs) == 6:  # in the second epoch, at a decayed rate
            raise KeyboardInterrupt

    optimizer.register_step_pre_hook(interrupt)
    with pytest.raises(KeyboardInterrupt):
        fit_world_model(model, linear_data(64), epochs=3, batch_size=16, tol=0.0, lr_schedule="cosine",
                        optimizer=optimizer, progress=False)
    assert lrs[-1] < 1e-3 and optimizer.param_groups[0]["lr"] == 1e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cosine_schedule_settles_where_a_constant_rate_bounces(seed):
    # an exact linear map, a step size at which Adam keeps jumping around the minimum: the same
    # model, data, seed and budget fit at least twice closer once the rate decays
    data, test = linear_data(800, seed=0), linear_data(400, seed=1)
    errors = {}
    for schedule in ("constant", "cosine"):
        torch.manual_seed(seed)
        model = CADYWorldModel(2, 1, hidden_sizes=(16, 16),
                               structure=CausalStructure.full(state_names=2, action_names=1))
        fit_world_model(model, data, epochs=24, batch_size=16, lr=1e-2, tol=0.0, lr_schedule=schedule,
                        progress=False, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            loc = model.predict(test["observation"], test["action"])[1]
        errors[schedule] = float((loc - test["next", "observation"]).square().mean())
    assert errors["cosine"] < 0.5 * errors["constant"], errors


def test_unknown_lr_schedule_is_refused():
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        fit_world_model(CADYWorldModel(2, 1), linear_data(8), epochs=1, lr_schedule="step", progress=False)
