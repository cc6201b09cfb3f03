# gymnasium Reacher-v5 (MuJoCo): a two-link arm reaches a target; the target (2 entries) is passed
# through, the other 8 entries are modelled. No preset (docs/tasks.md).
defaults:
  - base
  - _self_

task:
  name: reacher
  random_steps: 100    # trial 0: two 50-step random episodes
  max_steps: 50        # the env's episode length
  preset: null
trials: 15
eval:
  render: true
