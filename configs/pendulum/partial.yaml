# Pendulum grid solve, bounds: partial. The authors' setting: 0.7 s, WENO5 + TVD-RK3, CFL 0.8.
system:
  name: inverted_pendulum
model:
  kind: partial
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
out: results/pendulum/partial_grid.npz
