# A grid of cady_mbrl runs as Ray tasks (recipes/sweep.py, docs/sweeps.md). Each run composes
# `recipe` with `overrides`, one point of `grid` and `seed=<k>`, and trains in
# sweep_dir/<config>/seed<k>; the sweep then writes metrics.csv, returns.png and sweep.json there.
recipe: cartpole       # the recipe config every run composes: cartpole | pusher
grid:                  # key -> values; the sweep runs their product. Config groups work too (model=pets).
  model: [cady, pets]  # add an axis with '+grid.fit.epochs=[8,16]', drop one with '~grid.model'
seeds: [0, 1, 2]
overrides: []          # for every run, before the grid point: 'overrides=["trials=5"]'
sweep_dir: runs/sweeps/${recipe}
max_retries: 1         # a run that raises is tried 1 + max_retries times, then reported failed
fail_on_purpose: null  # <config>/seed<k> or <config>: those runs raise before training (tests)

ray:
  address: null        # null: a new local Ray bound to 127.0.0.1; auto or <head-ip>:6379 joins a cluster
  num_cpus: null       # CPUs of the local Ray; null = os.cpu_count()
  cpus_per_run: 1      # CPUs Ray reserves per run: the recipes train on threads=1
  object_store_mb: 100 # runs hand back small dicts, so the object store stays small
  worker_niceness: 0   # the runs' nice value; Ray's default 15 lets any other job on the machine starve them

hydra:
  run:
    dir: ${sweep_dir}  # Hydra's own files go into the sweep folder
  output_subdir: hydra
  job:
    chdir: false
