# `robustreach reproduce turtlebot --config configs/turtlebot/reproduce.yaml [--quick]`
# The paper's TurtleBot study in simulation (issue 7): PayloadTurtleBot = the real vehicle, Dubins3D = the
# nominal model. --quick replaces the ensemble by 3 x 128 / 20 epochs, the grids by 41x41x32x15 and
# 61x61x48, and the neural fit by 4000 steps of 4096 points (TurtleBotStudyConfig.quick).
study:
  system:
    name: payload_turtlebot
    params: {}
  nominal:
    name: dubins3d
    params: {speed: 0.25, max_turn_rate: 1.0}
  data:
    trajectories: 120
    duration: 5.0
    dt: 0.05
    hold_steps: 10          # a random set point every 0.5 s (1: every sample; see TurtleBotDataConfig)
    state_noise_std: 0.002
    start_box: 0.3
    start_omega: 0.0
    seed: 0
  ensemble:
    num_members: 5
    hidden: [512, 512, 512]
    activation: relu
    lr: 0.001
    input_dims: [2, 3]      # theta, omega: the dynamics do not depend on px, py
    periodic_inputs: [2]
    max_epochs: 40
    seed: 0
  batch_size: 256
  alpha: 3.0
  gamma: 3.0
  horizon: 10.0             # grid solves (each reports its set change since convergence_check * horizon)
  neural_horizon: 6.0       # the neural solve: the set has nearly converged by 6 s and the PINN is more accurate
  convergence_check: 0.8
  grid_shape: [51, 51, 40, 17]
  dubins_grid_shape: [81, 81, 64]
  accuracy: very_high
  calibrated: true          # issue 17: split-conformal multipliers on the ensemble's spread
  calibration_level: 0.99   # 1 - epsilon per component
  calibration_trajectories: 120  # held-out runs recorded like the training runs (another seed)
  neural: true
  value:
    network: siren
    hidden: [128, 128, 128]
    first_omega: 10.0
    hidden_omega: 30.0
    steps: 4000
    batch_points: 8192
    lr: 0.001
    lr_final_ratio: 0.05
    lr_decay_fraction: 0.5
    curriculum_fraction: 0.8  # open the time-to-go range slowly (0.2 left V ~ l: IoU 0.69)
    pool_size: 200000
    validation_interval: 1000
    table_resolution: 121
    sampling: level           # a quarter of each batch at the network's zero level set
    rollout_weight: 2.0       # the network's own rollout outcomes as targets (README, session 19)
    rollout_every: 100
    rollout_dt: 0.05
    rollout_batch: 4096
    rollout_starts: 1024
    rollout_pessimism: 0.8
    seed: 0
  certify: true             # raise the neural level until worst-case rollouts on the learned model stay inside
  certify_samples: 2000
  certify_dt: 0.01
  truth: true
  evaluation:
    starts: 200
    candidates: 50000
    start_omega: 0.5
    duration: 20.0
    dt: 0.05
    filter_threshold: 0.03
    figure_starts: 2
    seed: 1
  slice_theta: 0.7
  slice_omega: 0.0
  seed: 0
out: results/turtlebot
