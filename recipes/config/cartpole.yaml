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
