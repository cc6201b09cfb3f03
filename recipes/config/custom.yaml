# A task of your own package (docs/byo_env.md):
#   python recipes/cady_mbrl.py --config-name custom task.name=mine +task.spec._target_=my_package.make_task
# No preset (the class defaults: widths that scale with the task's variables), the env's reward as
# the planner's objective, every transition attributed. The run settings below are a start: set
# them for your env on the command line or in a config of your own beside this one.
defaults:
  - base
  - _self_

task:
  name: custom
  random_steps: 200    # trial 0: random actions, over as many episodes as that takes
  max_steps: 200       # episode length of a planner trial
  preset: null
trials: 10
