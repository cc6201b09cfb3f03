# Continuous cartpole (mbrl-lib's physics), 200-step episodes.
defaults:
  - base
  - _self_

task:
  name: cartpole
  env_id: torchrl_cady/ContinuousCartPole-v0
  random_steps: 200    # trial 0: 200 random steps over as many episodes as that takes (mbrl-lib)
  max_steps: 200       # episode length of a planner trial
  preset: cartpole     # CADY: three hidden layers of width 3 (230 parameters)
trials: 10
planner:
  objective: upright   # the survival reward x (1 - 0.1 (theta / 12 deg)^2), which ranks the candidates that the
                       # env's 1 per step alive ties (docs/cartpole_ablation.md). reward: the paper's (the env's own)
model:
  ig_data: random      # the structure attributed on trial 0's random-action transitions (the fits use all), where
                       # theta's effect shows (docs/cartpole_ablation.md); all: the paper's (PETS ignores it)
