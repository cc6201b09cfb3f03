"""Device-agnostic planning: every planner and model runs on the ``meta`` device end to end.

A meta tensor has a shape and a dtype but no data, so any host synchronisation in the hot loop
(``.item()``, ``bool(tensor)``, a data-dependent shape) fails here, and anything created on the
CPU by mistake shows up as a device mismatch. CI has no GPU; this is what stands in for it.
"""
import pytest
import torch
from torchrl.data import Bounded

from torchrl_cady import CADYWorldModel, PETSWorldModel
from torchrl_cady.envs.cartpole import cartpole_reward, cartpole_termination
from torchrl_cady.envs.pusher import pusher_reward
from torchrl_cady.planners import CEMPlanner, MPPIPlanner
from torchrl_cady.world_models import PartialStateModel

MODELS = {
    "cady_fused": lambda: CADYWorldModel.from_preset("cartpole", 4, 1),
    "cady_most_likely": lambda: CADYWorldModel.from_preset("cartpole", 4, 1, mask_mode="most_likely"),
    "cady_members": lambda: CADYWorldModel.from_preset("cartpole", 4, 1, members=3),  # predict path
    "pets_tsinf": lambda: PETSWorldModel.from_preset("pets_s", 4, 1, member_propagation="tsinf"),
    "pets_ts1": lambda: PETSWorldModel.from_preset("pets_s", 4, 1, member_propagation="ts1"),
}


@pytest.mark.parametrize("planner_cls", [CEMPlanner, MPPIPlanner])
@pytest.mark.parametrize("model", sorted(MODELS))
@pytest.mark.parametrize("propagation", ["sample", "mean"])
def test_planning_on_the_meta_device(planner_cls, model, propagation):
    world_model = MODELS[model]().to("meta").eval()
    planner = planner_cls(world_model, cartpole_reward, cartpole_termination, Bounded(-1.0, 1.0, shape=(1,)),
                          population=20, horizon=4, iterations=2, particles=2, propagation=propagation)
    action, plan = planner.plan(torch.zeros(3, 4, device="meta"))
    assert action.device.type == "meta" and action.shape == (3, 1) and plan.shape == (3, 4, 1)


def test_partial_state_model_on_the_meta_device():
    """Pusher's layout: 20 modelled entries (more than the fused step takes: predict path), 3 passed through."""
    model = PartialStateModel(CADYWorldModel(20, 7, hidden_sizes=(4,)), 23, list(range(20))).to("meta").eval()
    planner = CEMPlanner(model, pusher_reward, None, Bounded(-2.0, 2.0, shape=(7,)), population=20, horizon=3,
                         iterations=1)
    action, _ = planner.plan(torch.zeros(23, device="meta"))
    assert action.device.type == "meta" and action.shape == (7,)
