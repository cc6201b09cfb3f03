# Per-trial fitting that keeps a default Cartpole run within the run-time target on 2 CPU cores.
# Both f^C and f^D are warm-started from the previous trial, so a short refit per trial suffices.
epochs: 16             # paper: up to 64 (from scratch); warm starts make 16 per trial enough
batch_size: 8          # the paper's 8: frequent mask resampling
lr: 3.0e-3             # the paper's Adam learning rate
lr_schedule: constant  # the paper's; cosine (the library's default from scratch) made Pusher plan worse (docs/recipes.md)
tol: 1.0e-3            # the paper's early-stopping threshold on the epoch-loss change
patience: 1            # the paper's rule: the first epoch below tol stops (library default: 5)
weight_decay: 1.0e-3   # not in the paper: shrinks f^C's spurious attributions (AUROC)
dynamics_weight_decay: 0.0   # f^D's own (null: weight_decay): the decay is there for f^C's attributions, and
                             # under it f^D's decoders cannot undo gates below 1 on real edges (docs/tasks.md)
every_steps: null       # also refit every this many env steps within a planner trial (mbrl-lib's PETS: 50); null: once per trial
