"""The public API's contract: the call forms users write, inside torchrl's own machinery.

The README's example runs verbatim in tests/test_tutorials.py; these are the other forms the
docs promise. A name that moved or was renamed keeps working for a release with a
DeprecationWarning; a removed one is gone.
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


@pytest.mark.parametrize("old, new, value", [
    ("PROPAGATION_MODES", "STATE_PROPAGATIONS", ("sample", "mean")),
    ("PROPAGATIONS", "PETSWorldModel.member_propagations", ("ts1", "tsinf")),
    ("LR_SCHEDULE", "fit_world_model", "cosine"),
])
def test_renamed_world_model_names_still_work_with_a_warning(old, new, value):
    import torchrl_cady.world_models as world_models

    with pytest.warns(DeprecationWarning, match=f"world_models.{old} is renamed: use .*{new}"):
        assert getattr(world_models, old) == value


def test_renamed_pets_keywords_and_attributes_still_work_with_a_warning():
    from torchrl_cady.world_models import PETSWorldModel

    with pytest.warns(DeprecationWarning, match=r"ensemble_size=\.\.\.\) is renamed PETSWorldModel\(members="):
        model = PETSWorldModel(4, 1, ensemble_size=3, hidden_sizes=(8,))
    with pytest.warns(DeprecationWarning, match=r"propagation=\.\.\.\) is renamed .*member_propagation="):
        tsinf = PETSWorldModel.from_preset("pets_s", 4, 1, propagation="tsinf")
    assert model.members == 3 and tsinf.member_propagation == "tsinf" and tsinf.members == 2
    with pytest.warns(DeprecationWarning, match="ensemble_size is renamed PETSWorldModel.members"):
        assert model.ensemble_size == 3
    with pytest.warns(DeprecationWarning, match="propagation is renamed PETSWorldModel.member_propagation"):
        model.propagation = "tsinf"
    assert model.member_propagation == "tsinf"
    with pytest.raises(TypeError, match="pass members= only"):
        PETSWorldModel(4, 1, members=2, ensemble_size=3)


def test_per_task_names_left_the_envs_namespace_and_still_work_with_a_warning():
    import importlib

    import torchrl_cady.envs as envs

    for name, module in envs._MOVED_TO.items():
        home = importlib.import_module(f"torchrl_cady.envs.{module}")
        assert name not in envs.__all__ and name in home.__all__, name
        with pytest.warns(DeprecationWarning, match=f"envs.{name} moved to torchrl_cady.envs.{module}.{name}"):
            assert getattr(envs, name) is getattr(home, name)


@pytest.mark.parametrize("module, name", [
    ("torchrl_cady.envs", "DiffDriveObjective"), ("torchrl_cady.envs", "PurePursuit"),
    ("torchrl_cady.envs", "plot_mission"), ("torchrl_cady.planners", "TensorDictPredictor"),
    ("torchrl_cady.planners", "as_predictor"), ("torchrl_cady.planners", "_refit"),
])
def test_removed_names_are_gone(module, name):
    import importlib

    with pytest.raises(AttributeError):
        getattr(importlib.import_module(module), name)


def test_every_public_name_is_importable():
    for module in (torchrl_cady, torchrl_cady.world_models, torchrl_cady.causal, torchrl_cady.planners, torchrl_cady.envs,
                   torchrl_cady.adaptation):
        for name in module.__all__:
            assert getattr(module, name) is not None, f"{module.__name__}.{name}"
