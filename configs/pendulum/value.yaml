# Neural (DeepReach-style) robust value of the pendulum: ours, alpha = gamma = 3, 0.7 s.
system:
  name: inverted_pendulum
model:
  kind: ours
  ensemble: checkpoints/pendulum/ensemble.ckpt
  alpha: 3.0
  gamma: 3.0
value:
  network: siren
  hidden: [128, 128, 128]
  steps: 4000
  batch_points: 8192
  lr: 0.0002
  curriculum_fraction: 0.5
  sampling: uniform
  validation_interval: 500
  table_resolution: 201
  seed: 0
trainer:
  accelerator: cpu
  devices: 1
logger:
  kind: wandb
horizon: 0.7
reference: checkpoints/pendulum/robust_grid.npz   # validation metrics against the grid every 500 steps
out: results/pendulum/robust_neural.ckpt
