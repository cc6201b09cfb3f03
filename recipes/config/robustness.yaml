# Robustness experiments of the paper (Q2, Q3): python recipes/robustness.py experiment=<name>
#   perturbation  (a) frozen sensor / observation noise, CADY vs PETS, and (b) CADY's distribution
#                 vs its single most likely graph, on Cartpole (and Pusher)
#   intervention  (c) control-gain interventions on the wheeled robot, one-step MSE before, after
#                 and after fine-tuning
#   navigation    (d) MPPI on a diff-drive mission under observation noise
# setting=full is the docs' setting (each within an hour on 2 CPU cores); setting=reduced merges
# the `reduced:` block below over everything (the tests' tiny run). Every cell is one JSON file
# under out_dir: a rerun skips finished cells.
experiment: perturbation
setting: full
seed: 0
device: auto           # auto: cuda when available, else cpu (envs always step on the CPU)
threads: 1             # torch threads; one is fastest for these models on a small CPU
out_dir: runs/robustness/${setting}
report_dir: ${out_dir}/${experiment}   # CSV, markdown table and PNG; the docs use docs/figures
progress: true

perturbation:
  tasks: [cartpole]    # add pusher: experiment.perturbation.tasks=[cartpole,pusher]
  # cady: the paper's f^D, masks resampled at every call (the distribution); cady_fixed: the same
  # trained f^D with its most likely graph (p > 0.5) as a fixed mask; cady_expected: f^D trained
  # and planned with p as soft gates (the library's default mask mode); pets: the PETS baseline.
  models: [cady, cady_fixed, cady_expected, pets]
  nominal_reps: 10
  frozen_reps: 5       # the paper: 5 runs per frozen variable
  noise_reps: 20       # the paper: 20 trials
  noise_variance: 0.05 # the paper's N(0, 0.05)
  frozen_fraction: 0.1 # freeze from step floor(0.1 * max_steps)
  frozen_variables: null  # null: every modelled state variable in turn; or a list of indices
  fixed_conditions: null  # conditions run for cady_fixed; null: all (Pusher: [nominal, noise])
  # Models come from the model-based RL recipe (cady_mbrl.train), trained once per task and model
  # into ${out_dir}/train/<task>_<model> (resumed if cut). These are its overrides.
  train:
    # Cartpole trains on the paper's objective (the env's reward) and attributes every transition,
    # not the recipe's ranked default (planner.objective=upright, model.ig_data=random)
    cartpole:
      cady: [trials=8, model.mask_mode=sample, planner.objective=reward, model.ig_data=all]   # the paper's setting
      cady_expected: [trials=8, model.mask_mode=expected, planner.objective=reward, model.ig_data=all]
      # A cheaper PETS planner than the paper's, for training and evaluation: 5 particles (one
      # per member), 100 candidates, 3 iterations. The paper's 20 x 500 x 5 costs ~5 s per action
      # on one CPU thread (a 200-step episode: ~16 min).
      pets: [model=pets, trials=8, planner.population=100, planner.particles=5, planner.iterations=3,
             planner.objective=reward, model.ig_data=null]
    pusher:
      # Both planners cheaper than the recipe's for Pusher (100 candidates, 3 iterations; PETS 5
      # particles): at 500 x 5 the CADY planner alone takes ~1-3.6 s per action on this machine.
      cady: [trials=6, planner.population=100, planner.iterations=3, model.mask_mode=sample]
      cady_expected: [trials=6, planner.population=100, planner.iterations=3, model.mask_mode=expected]
      pets: [model=pets, trials=6, planner.population=100, planner.particles=5, planner.iterations=3]
  # Planner overrides at evaluation, per model name of `train` (default: the training planner).
  planner:
    cady: {}
    pets: {}

# Shared by intervention and navigation: nominal data from a noisy pure-pursuit controller on
# random waypoint missions, and the models fitted on it once (into models_dir).
diff_drive:
  models_dir: ${out_dir}/diff_drive_models
  cady_mask_mode: sample  # CADY's f^D masks: sample (the paper's) | expected (the library's default) | ...
  train_episodes: 8
  episode_steps: 500
  mission: {waypoints: 40, arena: 4.0, min_gap: 1.0, reach_radius: 0.3}
  controller: {speed: 0.7, turn_gain: 1.5, noise: [0.3, 0.3], random_prob: 0.1}
  fit:
    # CADY: the paper's training (batch 8, Adam 3e-3, <= 64 epochs or loss change < 1e-3)
    cady: {epochs: 64, batch_size: 8, lr: 3.0e-3, lr_schedule: constant, weight_decay: 0.0, tol: 1.0e-3, patience: 1}
    # PETS and PETS (S): mbrl-lib's batch, learning rate and weight decay; 300 epochs (~4,700 steps)
    pets: {epochs: 300, batch_size: 256, lr: 7.5e-4, lr_schedule: constant, weight_decay: 3.0e-5, tol: 0.0}
    pets_s: {epochs: 300, batch_size: 256, lr: 7.5e-4, lr_schedule: constant, weight_decay: 3.0e-5, tol: 0.0}
  ig: {steps: 32, samples: 2000, rho_min: 0.02}

intervention:
  models: [cady, pets, pets_s]
  gains: [[0.5, 1.0], [1.0, 0.5], [0.5, 0.5], [1.5, 1.0]]   # on (v, omega)
  seeds: 5
  nominal_steps: 250   # the paper: 250 nominal steps, then 250 under the intervention
  intervention_steps: 250
  finetune_steps: 150  # fine-tune on steps [250, 400); score on the held-out [400, 500)
  finetune: {epochs: 20, batch_size: 16, lr: 1.0e-3, lr_schedule: constant, weight_decay: 0.0}   # same for every model
  mean_samples: 32     # predictions averaged per input: the predictive mean over masks / members

navigation:
  models: [cady, pets, truth]   # truth: the env's own kinematics (a perfect model), for reference
  mission: mission1
  noise_variances: [0.0, 0.01, 0.05, 0.1, 0.2, 0.5, 1.0]
  reps: 3
  max_steps: null      # null: the mission's time limit (mission1: 300 steps, 30 s)
  # MPPI. The paper's gamma 0.9 / sigma 0.01 do not fit this reward scale: with the true
  # kinematics the robot never reaches the first waypoint. These values reach every waypoint of
  # mission1 in ~130 steps with the true kinematics (see docs/results.md).
  # propagation: sample rolls the model's sampled next state out (mean: its predictive mean).
  planner: {population: 500, horizon: 10, iterations: 2, inverse_temperature: 10.0, noise_std: 0.4,
            noise_correlation: 0.4, particles: 1, propagation: sample}

reduced:
  perturbation:
    nominal_reps: 1
    frozen_reps: 1
    noise_reps: 1
    frozen_variables: [0, 2]
    models: [cady, cady_fixed, pets]   # the tests' run; cady_expected trains the same way
    train:
      cartpole:
        cady: [model.mask_mode=sample, planner.objective=reward, model.ig_data=all, trials=1, task.random_steps=60,
               task.max_steps=25, planner.population=40, planner.horizon=5, planner.iterations=2, fit.epochs=2,
               model.ig_samples=200, model.ig_steps=8]
        pets: [model=pets, model.preset=pets_s, planner.objective=reward, model.ig_data=null, trials=1, task.random_steps=60,
               task.max_steps=25, planner.population=40, planner.horizon=5, planner.iterations=2, planner.particles=2,
               fit.epochs=2]
  diff_drive:
    train_episodes: 2
    episode_steps: 120
    fit:
      cady: {epochs: 3}
      pets: {epochs: 5}
      pets_s: {epochs: 5}
    ig: {steps: 8, samples: 200}
  intervention:
    gains: [[0.5, 1.0], [1.0, 0.5]]
    seeds: 1
    nominal_steps: 60
    intervention_steps: 60
    finetune_steps: 30
    finetune: {epochs: 2}
    mean_samples: 4
  navigation:
    noise_variances: [0.0, 0.5]
    reps: 1
    max_steps: 40
    planner: {population: 50, horizon: 5, iterations: 1}

hydra:
  run:
    dir: ${out_dir}    # Hydra's own files go beside the cells
  output_subdir: hydra_${experiment}
  job:
    chdir: false
