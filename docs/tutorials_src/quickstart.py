"""
Quickstart: one CADY trial on the continuous cartpole
=====================================================

The CADY loop once, end to end, at settings small enough to run in seconds:

1. collect random transitions from ``torchrl_cady/ContinuousCartPole-v0``;
2. fit the fully wired contribution model :math:`f^C`;
3. estimate the causal structure :math:`p` from its Integrated Gradients;
4. fit the dynamics model :math:`f^D`, which draws a fresh mask :math:`M \\sim \\text{Bernoulli}(p)`
   at every call;
5. plan with :class:`~torchrl_cady.planners.CEMPlanner` on :math:`f^D` and run it on the real env.

The recipe (``recipes/cady_mbrl.py``) repeats steps 2 to 5 once per trial, with the paper's
settings; :doc:`/concepts` says what each step computes.
"""

# %%
# Random transitions
# ------------------
# The env is a plain torchrl :class:`~torchrl.envs.GymEnv`; importing :mod:`torchrl_cady.envs`
# registers its gymnasium id. With ``break_when_any_done=False`` the rollout resets the env
# whenever an episode ends, so 600 steps span several episodes.
import torch
from torchrl.envs import GymEnv

from torchrl_cady import CADYWorldModel, CausalStructure, estimate_causal_structure, fit_world_model
from torchrl_cady.envs import (
    CARTPOLE_ACTION_NAMES,
    CARTPOLE_ENV_ID,
    CARTPOLE_STATE_NAMES,
    cartpole_reward,
    cartpole_termination,
    cartpole_true_graph,
)
from torchrl_cady.planners import CEMPlanner

torch.manual_seed(0)
torch.set_num_threads(1)  # these models are tiny: one thread is the fastest on a laptop CPU
env = GymEnv(CARTPOLE_ENV_ID)
env.set_seed(0)
data = env.rollout(600, break_when_any_done=False)
print(data.batch_size, list(data.keys()))

# %%
# Phase 1: the contribution model :math:`f^C`
# --------------------------------------------
# :math:`f^C` has every edge on (``CausalStructure.full``), so its decoders may read every
# input. Variable names come from the env's module, dimensions from the names.
names = dict(state_names=CARTPOLE_STATE_NAMES, action_names=CARTPOLE_ACTION_NAMES)
f_c = CADYWorldModel.from_preset("cartpole", *names.values(), structure=CausalStructure.full(**names))
generator = torch.Generator().manual_seed(0)
fit_c = fit_world_model(f_c, data, epochs=12, batch_size=16, generator=generator, progress=False)
print(f"f^C: {fit_c.epochs} epochs, final training NLL {fit_c.train_losses[-1]:.3f}")

# %%
# Phase 2: the structure from Integrated Gradients
# ------------------------------------------------
# :func:`~torchrl_cady.causal.estimate_causal_structure` attributes :math:`f^C`'s predicted
# mean to its inputs and turns the mean absolute attributions into edge probabilities, indexed
# ``[input, output]``. Here 300 transitions and a 16-node quadrature keep it fast.
p = estimate_causal_structure(f_c, data["observation"], data["action"], steps=16, max_samples=300,
                              generator=generator)
print(p)
truth = cartpole_true_graph()
print(f"AUROC against the true graph: {p.auroc(truth):.3f}")

# %%
# The heatmap puts the learned :math:`p` beside the cartpole's true graph. After one short fit on
# 600 random steps, :math:`p` is rough; :doc:`/causal_discovery` measures the paper's settings
# (2,000 transitions, up to 64 epochs), where the identifiable edges rank above every non-edge
# on 9 of 10 seeds.
p.plot(truth=truth, title="learned p after one short fit")

# %%
# The dynamics model :math:`f^D`
# ------------------------------
# :math:`f^D` is a fresh CADY model whose masks are drawn from :math:`p`: a new
# :math:`M \sim \text{Bernoulli}(p)` at every forward call, in training and in planning.
f_d = CADYWorldModel.from_preset("cartpole", *names.values(), structure=p)
fit_d = fit_world_model(f_d, data, epochs=12, batch_size=16, generator=generator, progress=False)
obs, action = data["observation"][:5], data["action"][:5]
next_obs, loc, scale = f_d.predict(obs, action)  # the tensor-level call planners use
print("one-step error of the mean:", (loc - data["next", "observation"][:5]).abs().mean().item())

# %%
# Planning with CEM on :math:`f^D`
# ---------------------------------
# The planner is a TensorDict module: it reads ``observation`` and writes ``action``, and it keeps
# its warm-start plan in the TensorDict under ``cem_plan``. The primer it makes adds that entry
# to the env, so every reset starts from a fresh plan. Reward and termination are the env's own
# batched torch functions.
from torchrl.envs import TransformedEnv

planner = CEMPlanner(f_d, cartpole_reward, cartpole_termination, env.action_spec,
                     population=200, horizon=12, iterations=3)
real = TransformedEnv(GymEnv(CARTPOLE_ENV_ID), planner.make_tensordict_primer())
real.set_seed(1)
with torch.no_grad():
    episode = real.rollout(60, planner)
print(f"{episode.numel()} steps, return {episode['next', 'reward'].sum().item():.0f}")
