# gymnasium-robotics PointMaze_UMazeDense-v3: a point mass navigates a U maze to a goal (passed
# through, not modelled). The objective is the env's dense reward exp(-distance), which knows
# nothing of the walls. No preset (docs/tasks.md).
defaults:
  - base
  - _self_

task:
  name: point_maze
  random_steps: 300    # trial 0: one 300-step random episode
  max_steps: 300       # the env's episode length
  preset: null
trials: 10
planner:
  horizon: 30          # 0.3 s: the ball covers at most 1.5 cells
eval:
  render: true
