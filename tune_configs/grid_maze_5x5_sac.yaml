# SAC (§VI.E) on the open 5x5 grid (§III.D) with penalty + bidirectional learning (Table I's last
# column). About a minute on 2 cores; tests/learning/test_off_policy_learning.py runs it.
#   bidirpen train --config tune_configs/grid_maze_5x5_sac.yaml
base: grid_maze_5x5.yaml
name: grid-5x5-sac
env:
  num_envs_per_env_runner: 4
algorithm:
  name: sac
  sac:
    # The success reward is a sparse 1.0: a per-step entropy bonus α·H (H ≤ ln 8) summed over
    # the horizon must not outvalue reaching the goal, so α starts small and decays towards the
    # 'auto' target. Measured: α₀ = 0.1 with RLlib's other defaults needed 4–6k steps (47 % /
    # 100 % success), α₀ = 0.05 with a positive target entropy 0.5 stalled at 0–63 % at 5k.
    initial_alpha: 0.005
    actor_lr: 1.0e-3
    critic_lr: 1.0e-3
    tau: 0.02
    train_batch_size: 32
    learning_starts: 500
    # One critic/actor update per env step (32 replayed transitions per sampled one).
    training_intensity: 32
stop:
  env_steps: 4000
