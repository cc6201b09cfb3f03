# The paper's training setting: batch 8 (frequent mask resampling), up to 64 epochs, Adam 3e-3.
epochs: 64
batch_size: 8
lr: 3.0e-3
tol: 1.0e-3
weight_decay: 0.0
