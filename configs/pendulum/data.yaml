# Pendulum data as in the paper: rollouts from uniform random states, a fresh uniform random torque
# each step, forward Euler dt = 0.01, exact derivative labels. M = 300 training samples.
system:
  name: inverted_pendulum
data:
  num_samples: 375        # 300 train + 75 validation (fit-ensemble splits 0.8 / 0.2)
  dt: 0.01
  max_steps: 100
  labels: exact
  seed: 0
out: results/pendulum/data.npz
