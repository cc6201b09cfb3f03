# gymnasium Pusher-v5 (MuJoCo): the model covers the 20 dynamic dims; the 3 goal coordinates
# are constant within an episode and are passed through, not modelled.
defaults:
  - base
  - _self_

task:
  name: pusher
  env_id: Pusher-v5
  random_steps: 100    # trial 0: one 100-step random episode
  max_steps: 100       # Pusher-v5's episode length
  preset: pusher       # CADY: decoder width 13
trials: 15
planner:
  horizon: 25          # PETS's pusher horizon
model:
  ig_samples: 500      # attributing 2,000 transitions x 32 path points takes ~20 s per trial here
eval:
  render: true         # one rendered evaluation episode after the last trial (needs an OpenGL backend)
