# Diffusion Policy (Chi et al. 2023; §VI.C) on ManiSkill3 PickCube-v1, state observations, CPU
# simulator, from 100 motion-planning demos (generated on first use, converted to
# pd_ee_delta_pos as ManiSkill's own state-based DP baseline trains it).
#   bidirpen train --config tune_configs/pickcube_dp.yaml --set algorithm.dp.self_imitation=false \
#       --set stop.iterations=100                               # plain DP, the reference row
#   bidirpen ablate --config tune_configs/pickcube_dp.yaml      # the four configurations
base: base.yaml
name: pickcube-dp
env:
  name: PickCube-v1
  control_mode: pd_ee_delta_pos
  reward_mode: sparse
  num_envs_per_env_runner: 1
  num_demos: 100
  # The motion-planning demos first succeed at step 73 (median of 100; 3 of 100 within 50), and
  # DP imitates their pace: PickCube's own 50-step limit leaves it no time. 100, as ManiSkill's
  # DP baseline evaluates it (docs/method.md "Diffusion Policy", paragraph "Time limit": both
  # limits are reported).
  max_episode_steps: 100
algorithm:
  name: dp
  dp:
    # lr 1e-3 and batch 64 instead of Chi et al.'s 1e-4 and ManiSkill's 1024: on 2 cores plain DP
    # learnt PickCube to 85/100 in 10k steps at these (40/100 at 7k with lr 1e-4, batch 128) and
    # PushCube to 0.75 (3 seeds) in 800 steps
    # (docs/experiments/2026-12-17-pickcube-diffusion-policy.md, "lr 1e-3, batch 64";
    # docs/experiments/2026-12-16-learning-test-thresholds.md,
    # "Diffusion Policy PushCube learning test").
    lr: 0.001
    batch_size: 64
    gradient_steps_per_iteration: 100
    rollout_steps_per_iteration: 200
penalty:
  unused_mode: off_reference
stop:
  env_steps: 20000
  iterations: 100
evaluation:
  episodes: 100
  interval_iterations: 10
  interval_episodes: 20
ablation:
  algorithms: [dp]
  variants: [baseline, penalty, bidirectional, penalty_bidirectional]
  seeds: [0, 1, 2]
  max_concurrent_trials: 1
