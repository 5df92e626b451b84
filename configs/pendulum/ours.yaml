# The pendulum grid solve, the authors' setting: 0.7 s, WENO5 + TVD-RK3, CFL 0.8, 201 x 201.
# One config for every kind of bounds; pick the kind on the command line, the output follows it
# ({model.kind} in `out` is filled from the config):
#   robustreach solve-grid --config configs/pendulum/ours.yaml                     # -> results/pendulum/ours_grid.npz
#   robustreach solve-grid --config configs/pendulum/ours.yaml --model.kind=truth  # -> results/pendulum/truth_grid.npz
#   --model.kind=mean | conformal | partial                                         # the baselines, likewise
# The learned kinds read the shipped ensemble; one you fitted yourself (configs/pendulum/ensemble.yaml)
# is `--model.ensemble=results/pendulum/ensemble.ckpt`. `truth` ignores the model's other keys.
system:
  name: inverted_pendulum
model:
  kind: ours
  ensemble: checkpoints/pendulum/ensemble.ckpt
  alpha: 3.0
  gamma: 3.0
  coverage: 0.95
  calibration_samples: 5000
grid:
  shape: [201, 201]
  horizon: 0.7
  accuracy: very_high
solver:
  dissipation: global
  cfl: 0.8
  compile: auto
out: results/pendulum/{model.kind}_grid.npz
