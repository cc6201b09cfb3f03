# @package _global_
# PETS baseline (mbrl-lib's tutorial): 5 x 3 x 200 Gaussian ensemble, its training defaults.
defaults:
  - /schema/model/pets@model   # PETSModelConfig (recipes/config_schema.py)
  - _self_

model:
  name: pets
  preset: cartpole     # 5 members x 3 hidden layers of 200 (416,048 parameters on cartpole)
  propagation: tsinf   # fixed member per particle (TSinf); ts1 = random member per step
fit:
  epochs: 25           # mbrl-lib: 25 epochs per retraining
  batch_size: 256      # mbrl-lib
  lr: 7.5e-4           # mbrl-lib
  weight_decay: 3.0e-5 # mbrl-lib
  tol: 0.0             # no early stop
planner:
  particles: 20        # mbrl-lib's 20 particles
