# The paper's training setting: batch 8 (frequent mask resampling), up to 64 epochs, Adam 3e-3.
epochs: 64
batch_size: 8
lr: 3.0e-3
lr_schedule: constant
tol: 1.0e-3
patience: 1        # the paper's rule: the first epoch whose loss change is below tol stops
weight_decay: 0.0
every_steps: null  # also refit every this many env steps within a trial (mbrl-lib's PETS: 50)
