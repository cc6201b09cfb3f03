# gymnasium-robotics FetchReachDense-v4: move the gripper to a goal (passed through, with the
# blocked fingers). No preset (docs/tasks.md).
defaults:
  - base
  - _self_

task:
  name: fetch_reach
  random_steps: 100    # trial 0: two 50-step random episodes
  max_steps: 50        # the env's episode length
  preset: null
trials: 10
planner:
  horizon: 10          # the gripper moves at most about 0.05 per step; goals lie within about 0.3
eval:
  render: true
