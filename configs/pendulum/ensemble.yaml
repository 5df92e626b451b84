# The paper's pendulum ensemble: 5 members, 3 x 256 ReLU, Adam 2e-4, batch 256, 128 epochs.
data: results/pendulum/data.npz
model:
  num_members: 5
  hidden: [256, 256, 256]
  activation: relu
  lr: 0.0002
  periodic_inputs: [0]   # theta enters as (sin, cos)
  bootstrap: false
  seed: 0
  max_epochs: 128
split:
  fractions: [0.8, 0.2, 0.0]
  batch_size: 256
  seed: 0
trainer:
  accelerator: cpu
  devices: 1
logger:
  kind: wandb          # offline; `wandb sync logs/wandb/offline-run-*` uploads later. `csv` needs nothing.
out: results/pendulum/ensemble.ckpt   # never the shipped checkpoints/pendulum/ensemble.ckpt (scripts/make_pendulum_checkpoints.py makes it)
