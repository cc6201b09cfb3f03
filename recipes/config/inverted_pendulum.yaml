# gymnasium InvertedPendulum-v5 (MuJoCo): keep the pole within 0.2 rad for 1000 steps. No preset:
# CADY uses the class defaults (docs/tasks.md).
defaults:
  - base
  - _self_

task:
  name: inverted_pendulum
  random_steps: 200    # trial 0: 200 random steps (random episodes last about 5-30 steps)
  max_steps: 1000      # the env's episode length
  preset: null         # no architecture preset: CADYWorldModel's defaults
trials: 10
planner:
  objective: steady    # the survival reward minus saturating penalties on the angle, the cart's speed and its
                       # position (SteadyObjective), so the plan keeps the cart off the rail (docs/tasks.md).
                       # reward: the env's own
eval:
  render: true
