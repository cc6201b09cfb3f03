"""
Quickstart: one CADY trial on the continuous cartpole
=====================================================

The CADY loop once, end to end, at settings small enough to run in seconds:

1. collect random transitions from ``torchrl_cady/ContinuousCartPole-v0``;
2. fit the fully wired contribution model :math:`f^C`;
3. estimate the causal structure :math:`p` from its Integrated Gradients;
4. fit the dynamics model :math:`f^D`, whose latent is gated by :math:`p` (the default mask mode
   ``"expected"``; ``mask_mode="sample"``, the paper's, draws a fresh mask
   :math:`M \\sim \\text{Bernoulli}(p)` at every call);
5. plan with :class:`~torchrl_cady.planners.CEMPlanner` on :math:`f^D` and run it on the real env.

The recipe (``recipes/cady_mbrl.py``) repeats steps 2 to 5 once per trial with its own settings
(``fit=fast``: 16 warm-started epochs per refit at a constant learning rate, the paper's batch 8
and Adam 3e-3, weight decay 1e-3 on :math:`f^C` only; on Cartpole the ranked ``upright``
objective and the structure attributed on trial 0's random transitions; every key in
:doc:`/defaults`); :doc:`/concepts` says what each step computes.
"""

# %%
# The task and random transitions
# --------------------------------
# :func:`~torchrl_cady.envs.get_task` reads the task registry: a
# :class:`~torchrl_cady.envs.TaskSpec` holds the env, the variable names, the batched reward and
# termination the planner scores with, and the true causal graph. ``make_env`` gives a plain
# torchrl env; with ``break_when_any_done=False`` its rollout resets whenever an episode ends, so
# 600 random steps span several episodes.
import torch

from torchrl_cady import CADYWorldModel, CausalStructure, estimate_causal_structure, fit_world_model
from torchrl_cady.envs import get_task
from torchrl_cady.planners import CEMPlanner

torch.manual_seed(0)
torch.set_num_threads(1)  # these models are tiny: one thread is the fastest on a laptop CPU
task = get_task("cartpole")
env = task.make_env(seed=0)
data = env.rollout(600, break_when_any_done=False)
print(task.state_names, task.action_names, data.batch_size)

# %%
# Phase 1: the contribution model :math:`f^C`
# --------------------------------------------
# :math:`f^C` has every edge on (``CausalStructure.full``), so its decoders may read every
# input. Its variables are the task's.
names = dict(state_names=task.state_names, action_names=task.action_names)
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
truth = task.truth()
print(f"AUROC against the true graph: {p.auroc(truth):.3f}")

# %%
# The heatmap puts the learned :math:`p` beside the cartpole's true graph. After one short fit on
# 600 random steps, :math:`p` is rough; :doc:`/causal_discovery` measures the paper's fit
# (2,000 transitions, up to 64 epochs), where the identifiable edges rank above every non-edge
# on 9 of 10 seeds.
p.plot(truth=truth, title="learned p after one short fit")

# %%
# The dynamics model :math:`f^D`
# ------------------------------
# :math:`f^D` is a fresh CADY model whose latent each decoder reads through :math:`p`: by default
# as soft gates, ``encoder(x) * p`` (mask mode ``"expected"``, the measured best); with
# ``mask_mode="sample"`` (the paper) a new :math:`M \sim \text{Bernoulli}(p)` at every forward
# call, in training and in planning.
f_d = CADYWorldModel.from_preset("cartpole", *names.values(), structure=p)
fit_d = fit_world_model(f_d, data, epochs=12, batch_size=16, generator=generator, progress=False)
obs, action = data["observation"][:5], data["action"][:5]
next_obs, loc, scale = f_d.predict(obs, action)  # one step, plain tensors
print("one-step error of the mean:", (loc - data["next", "observation"][:5]).abs().mean().item())
# many steps at once, what the planners call: 5 start states, 10 time-major actions each
states = f_d.rollout(obs, torch.zeros(10, 5, 1))
print("imagined states:", tuple(states.shape))

# %%
# Planning with CEM on :math:`f^D`
# ---------------------------------
# The planner is a TensorDict module: it reads ``observation`` and writes ``action``, and it keeps
# its warm-start plan in the TensorDict under ``cem_plan``. The primer it makes adds that entry
# to the env, so every reset starts from a fresh plan. Reward and termination are the task's own
# batched torch functions, the ones the env steps with.
from torchrl.envs import TransformedEnv

planner = CEMPlanner(f_d, task.reward_fn, task.termination_fn, env.action_spec,
                     population=200, horizon=12, iterations=3)
real = TransformedEnv(task.make_env(seed=1), planner.make_tensordict_primer())
with torch.no_grad():
    episode = real.rollout(60, planner)
print(f"{episode.numel()} steps, return {episode['next', 'reward'].sum().item():.0f}")

# %%
# :func:`~torchrl_cady.fit_cady` runs the two phases and the fit of :math:`f^D` in one call (what
# the recipe does every trial, warm-starting both fits); the steps above are its pieces.
