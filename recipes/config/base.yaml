# Shared settings of the CADY model-based RL recipes. Task files (cartpole.yaml, pusher.yaml)
# build on this one. Dimensions are never set here: they come from the env's specs. The schema
# (types, ranges, the keys a config may lack) is recipes/config_schema.py.
defaults:
  - recipe_schema      # RecipeConfig: Hydra refuses a wrong type or an unknown key while composing
  - fit: fast          # fit/fast.yaml meets the run-time targets; fit=paper is the paper's setting
  - model: cady        # model=pets for the PETS baseline
  - _self_

seed: 0
trials: 10             # planner trials 1..T after the random trial 0
device: cpu
threads: 1             # torch threads; on 2 cores one thread is fastest for these small models
resume: false          # continue a killed run from its last checkpoint in run_dir
run_dir: runs/${task.name}/${model.name}_seed${seed}
progress: true         # tqdm bars over trials and within a trial
collect_chunk: 25      # frames per collector batch while collecting an episode
stop_after_trial: null # stop early after this trial (a killed run, for the resume test)

planner:
  name: cem
  population: 500      # PETS tutorial's 500 candidates
  horizon: 15          # PETS cartpole horizon
  iterations: 5        # PETS
  elite_ratio: 0.1     # the paper
  alpha: 0.1           # the paper (weight of the old mean/variance in the blend)
  particles: 1         # model rollouts per candidate, scored by their mean return
  particle_reduction: mean  # a candidate's score from its particles' returns: mean | max (optimism: see
                            # model.member_propagation)
  exploration_weight: 0.0  # > 0: a bonus for the particles' disagreement on exploration_variables (needs
                           # particles >= 2; with members under tsinf: where f^D's members disagree)
  exploration_variables: null  # the observation's variable names the bonus measures (null: all of them)
  propagation: sample  # what an imagined step moves to: sample (the model's sampled next state) | mean (its mean)
  min_std: 0.0
  noise_correlation: null  # the sampling noise's lag-one correlation in [0, 1); null: each planner's own
                           # default (CEM 0, MPPI 0.4). Pusher with CEM: docs/recipes.md
  objective: reward    # what the planner scores: reward (the env's own) | a task's named objective (cartpole.yaml
                       # plans on upright: docs/cartpole_ablation.md); returns logged are the env's

logger:
  backend: wandb       # wandb (offline unless WANDB_MODE says otherwise) | csv | tensorboard | none
  project: torchrl_cady
  mode: offline        # wandb mode: works with no network and no API key

hydra:
  callbacks:
    check_config:      # the config checked before Hydra creates the run folder
      _target_: config_schema.CheckConfig
  run:
    dir: ${run_dir}    # Hydra's own files go into the run folder too
  output_subdir: hydra
  job:
    chdir: false

eval:
  episodes: 5          # fixed-seed evaluation episodes with the planner after every planner trial (0: none)
  seed: 1000000        # their env seeds are seed, seed + 1, ...: the same starts in every trial, run and model
  render: false        # render one evaluation episode after the last trial (MuJoCo and robotics task configs)

adapt:                 # follow a change within a planner trial (recipes/adaptation.py, docs/adaptation.md)
  enabled: false
  method: reestimate   # after an alarm: reestimate (CADY: f^C, p and f^D refitted on the window) | finetune
                       # (f^D alone, its structure kept: the paper's Q3, and how PETS adapts) | detect (alarms only)
  window: 30           # transitions after the change's estimated onset that the adaptation fits on
  false_alarm_rate: 1.0e-3  # the detector's false alarms per step on in-distribution data, in (0, 1)
  drift: 0.5           # CUSUM allowance, in standard deviations of the score
  clip: 5.0            # upper clip of the standardised score (> drift): one outlier alone raises no alarm
  block: 20            # block length of the threshold's calibration bootstrap
  calibration_steps: 600  # the buffer's latest transitions the detector is calibrated on, each trial (150 gave
                          # 18.5 false alarms per 1,000 steps on Cartpole, 600 gave 0.4: docs/adaptation.md)
  epochs: 20           # epochs of each refit on the window
  lr: 1.0e-2           # their Adam rate (3e-3 left a removed edge's p higher: torchrl_cady.adaptation.ADAPT_FIT)
  history_fraction: 0.0  # share of older buffer transitions mixed into the refits, in [0, 1)
