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
  first_omega: 10.0
  steps: 3000
  batch_points: 4096
  lr: 0.001
  curriculum_fraction: 0.2
  sampling: uniform
  validation_interval: 500
  table_resolution: 201
  compile: true
  seed: 0
trainer:
  accelerator: cpu
  devices: 1
  default_root_dir: logs/value
logger:
  kind: wandb
horizon: 0.7
reference: checkpoints/pendulum/robust_grid.npz   # validation metrics against the grid every 500 steps
certify: 0                                        # e.g. 10000: certify the learned set after training
out: results/pendulum/robust_neural.ckpt
