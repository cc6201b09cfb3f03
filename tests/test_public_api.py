"""The public API's contract: the call forms users write, inside torchrl's own machinery.

The README's example runs verbatim in tests/test_tutorials.py; these are the other forms the
docs promise. A name that moved keeps working here with a DeprecationWarning.
"""
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

import torchrl_cady
import torchrl_cady.adaptation
from torchrl_cady import CADYWorldModel, CausalStructure, estimate_causal_structure, fit_world_model
from torchrl_cady.envs import ModelEnv, get_task
from torchrl_cady.planners import CEMPlanner

TASK = get_task("cartpole")
NAMES = dict(state_names=TASK.state_names, action_names=TASK.action_names)


@pytest.fixture(scope="module")
def transitions():
    env = TASK.make_env(seed=0)
    torch.manual_seed(0)
    return env.rollout(300, break_when_any_done=False)


def test_the_documented_call_forms(transitions):
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
    buffer.extend(transitions)
    torch.manual_seed(0)
    f_c = CADYWorldModel.from_preset("cartpole", *NAMES.values(), structure=CausalStructure.full(**NAMES))
    optimizer = torch.optim.Adam(f_c.parameters(), lr=3e-3)
    result = fit_world_model(f_c, buffer, optimizer=optimizer, progress=False, epochs=2)
    assert result.optimizer is optimizer and result.epochs == 2

    p = estimate_causal_structure(f_c, transitions["observation"], transitions["action"])
    torch.testing.assert_close(estimate_causal_structure(f_c, transitions).probs, p.probs)  # same sample, same p
    torch.testing.assert_close(estimate_causal_structure(f_c, buffer).probs, p.probs)

    f_d = CADYWorldModel.from_preset("cartpole", *NAMES.values())
    f_d.structure.set_probs(p.probs)
    assert torch.equal(f_d.structure.probs, p.probs)
    fit_world_model(f_d, buffer, progress=False, epochs=1)

    env = TASK.make_env(seed=1)
    planner = CEMPlanner(f_d, TASK.reward_fn, None, env.action_spec, population=50, horizon=5, iterations=2)
    collector = Collector(env, planner, frames_per_batch=10, total_frames=10, auto_register_policy_transforms=True)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 10 and bool(batch["action"].abs().le(1).all())


def test_torchrls_own_planner_over_model_env():
    env = TASK.make_env(seed=0)
    model = CADYWorldModel.from_preset("cartpole", *NAMES.values())
    imagined = ModelEnv(model, env, TASK.reward_fn, TASK.termination_fn,
                        initial_observations=lambda shape: torch.zeros(*shape, 4))
    planner = TorchRLCEMPlanner(imagined, planning_horizon=5, optim_steps=2, num_candidates=20, top_k=4)
    action = planner(imagined.reset())["action"]
    assert action.shape == (1,) and bool(action.abs().le(1).all())


@pytest.mark.parametrize("name, new", [("TensorDictPredictor", "TensorDictPredictor"), ("as_predictor", "as_world_model")])
def test_moved_names_still_work_with_a_warning(name, new):
    import torchrl_cady.planners as planners
    import torchrl_cady.world_models as world_models

    with pytest.warns(DeprecationWarning, match=f"moved to torchrl_cady.world_models.{new}"):
        old = getattr(planners, name)
    assert old is getattr(world_models, new)


def test_every_public_name_is_importable():
    for module in (torchrl_cady, torchrl_cady.world_models, torchrl_cady.causal, torchrl_cady.planners, torchrl_cady.envs,
                   torchrl_cady.adaptation):
        for name in module.__all__:
            assert getattr(module, name) is not None, f"{module.__name__}.{name}"
