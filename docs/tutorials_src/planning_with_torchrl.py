"""
Planning with torchrl's own planners over ``ModelEnv``
======================================================

:class:`~torchrl_cady.envs.ModelEnv` turns any of our world models into a torchrl env: a step is
one model prediction, scored by the real env's batched reward and termination functions, with the
real env's specs. Because it is an ordinary batch-unlocked :class:`~torchrl.envs.EnvBase`,
torchrl's own model-based tools run on it unchanged; here :class:`torchrl.modules.CEMPlanner`
plans through a CADY model, beside this library's :class:`~torchrl_cady.planners.CEMPlanner`.
"""

# %%
# A briefly fitted CADY model
# ---------------------------
# A short fit on random transitions is enough to show the plumbing; the recipe fits far longer.
import time

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

from torchrl_cady import CADYWorldModel, fit_world_model
from torchrl_cady.envs import ModelEnv, get_task
from torchrl_cady.planners import CEMPlanner

torch.manual_seed(0)
torch.set_num_threads(1)
task = get_task("cartpole")
real = task.make_env(seed=0)
data = real.rollout(400, break_when_any_done=False)
model = CADYWorldModel.from_preset("cartpole", task.state_names, task.action_names)
fit_world_model(model, data, epochs=8, batch_size=16, generator=torch.Generator().manual_seed(0), progress=False)

# %%
# The model as an env
# -------------------
# ``ModelEnv`` copies the real env's specs (without batch dimensions) and passes torchrl's
# :func:`~torchrl.envs.utils.check_env_specs`. It is batch-unlocked: one call steps any batch.
imagined = ModelEnv(model, real, task.reward_fn, task.termination_fn)
check_env_specs(imagined)
print("action bounds:", imagined.action_spec.space.low.item(), imagined.action_spec.space.high.item())

# %%
# Imagined rollouts start from real states when the reset is given them (``set_state=True``);
# here 8 rollouts of 5 steps from 8 real observations, one model call per step for all 8.
start = imagined.reset(TensorDict(observation=data["observation"][:8], batch_size=[8]), set_state=True)
dream = imagined.rollout(5, auto_reset=False, break_when_any_done=False, tensordict=start)
print(dream.batch_size, dream["next", "reward"].sum(-2).squeeze(-1))

# %%
# torchrl's CEMPlanner on it
# --------------------------
# :class:`torchrl.modules.CEMPlanner` rolls candidate action sequences out through the env it is
# given, so here it plans through the CADY model. (It starts every call from :math:`N(0, 1)` and
# needs ``top_k >= 2``.) It is a policy of the real env like any other.
torchrl_planner = TorchRLCEMPlanner(imagined, planning_horizon=10, optim_steps=3, num_candidates=100, top_k=10)
t0 = time.perf_counter()
with torch.no_grad():
    episode = real.rollout(20, torchrl_planner)
torchrl_ms = 1000 * (time.perf_counter() - t0) / episode.numel()
print(f"torchrl CEMPlanner: {episode.numel()} steps, return {episode['next', 'reward'].sum().item():.0f}")

# %%
# The same model with this library's CEMPlanner
# ---------------------------------------------
# :class:`~torchrl_cady.planners.CEMPlanner` calls the model's tensor-level ``rollout`` (the
# whole horizon in one call: CADY gates it with p, or in mask mode ``"sample"`` draws the
# horizon's masks, and steps a fused function)
# instead of stepping an env, and keeps a warm-start plan in the TensorDict (``cem_plan``, added
# by its primer). Same population, horizon and iterations:
ours = CEMPlanner(model, task.reward_fn, task.termination_fn, real.action_spec,
                  population=100, horizon=10, iterations=3)
real_with_plan = TransformedEnv(task.make_env(seed=0), ours.make_tensordict_primer())
t0 = time.perf_counter()
with torch.no_grad():
    episode = real_with_plan.rollout(20, ours)
ours_ms = 1000 * (time.perf_counter() - t0) / episode.numel()
print(f"torchrl_cady CEMPlanner: {episode.numel()} steps, return {episode['next', 'reward'].sum().item():.0f}")
print(f"ms per action on the machine that built these docs: torchrl {torchrl_ms:.1f}, torchrl_cady {ours_ms:.1f}")

# %%
# :doc:`/planning` measures both at the planners' defaults (population 500, horizon 15, 5
# iterations) on one CPU thread, where this library's planner is 6.3-7.1x faster on the same model.
