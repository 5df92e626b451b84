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
  steps: 500                 # with the rollout targets below (the study's recipe, experiments.pendulum.pendulum_value)
  batch_points: 4096
  lr: 0.001
  curriculum_fraction: 0.2
  sampling: uniform
  validation_interval: 500
  table_resolution: 201
  fields_from_table: true    # train on the fields the checkpoint stores (the ensemble evaluated on 201^2 nodes only)
  rollout_weight: 2.0        # the network's own saddle rollouts as targets: IoU 0.99 in 500 steps, not 1,200
  rollout_every: 100
  compile: auto              # eager at 500 steps: compiling costs more than it saves here (COMPILE_STEPS_FROM)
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
