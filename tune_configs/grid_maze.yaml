# The paper's grid maze (§III.A): PPO on the 8x8 maze with penalty + bidirectional learning
# (Table I's last column). About a minute on 2 cores:
#   bidirpen train --config tune_configs/grid_maze.yaml
base: base.yaml
name: grid-maze-ppo
env:
  name: GridMaze-8x8-v0
  observation: onehot
  random_start: true
  min_start_distance: 4
  num_envs_per_env_runner: 8
algorithm:
  train_batch_size: 2000
  minibatch_size: 256
  num_epochs: 8
  lr: 1.0e-3
  entropy_coeff: 0.01
penalty:
  enabled: true
  # ρ sized so a wandering episode's P_total is of the order of the success reward (1.0):
  # with ρ = 0.02 and squared deviations the penalty swamped the reward (0 % success at 60k steps).
  rho: 0.01
  norm: l2
  omega_f: 0.5
  omega_r: 0.5
  c_unused: 1.0
  unused_mode: off_reference
curriculum:
  bidirectional: true
  forward_fraction: 0.5
stop:
  env_steps: 60000
tracking:
  experiment_name: grid-maze
