# The main job (README's first command): a small Table I ablation and a small penalty-weight
# search on the paper's grid maze, sized for under 10 minutes on 2 cores.
#   bidirpen quickstart --config tune_configs/quickstart.yaml
base: grid_maze.yaml
name: quickstart
env:
  name: GridMaze-5x5-v0
  num_envs_per_env_runner: 4
algorithm:
  train_batch_size: 1000
  minibatch_size: 250
  num_epochs: 6
stop:
  env_steps: 20000
evaluation:
  episodes: 100
ablation:
  algorithms: [ppo]
  variants: [baseline, penalty, bidirectional, penalty_bidirectional]
  seeds: [0, 1, 2]
  max_concurrent_trials: 2
tune:
  num_samples: 4
  max_concurrent_trials: 2
  scheduler: asha
  grace_period: 4
  checkpoint_every: 4
  search_space:
    penalty.rho: {type: loguniform, low: 0.001, high: 0.05}
    penalty.omega_f: {type: uniform, low: 0.2, high: 0.8}
    curriculum.forward_fraction: {type: uniform, low: 0.3, high: 0.9}
tracking:
  experiment_name: bidirpen
