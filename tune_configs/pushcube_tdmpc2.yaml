# TD-MPC2 (Hansen et al. 2024; §VI.D) on ManiSkill3 PushCube-v1, state observations, CPU simulator,
# the small CPU model (docs/method.md "TD-MPC2"). ManiSkill's own TD-MPC2 baseline trains on the
# dense reward; the penalty shapes whichever reward the task gives. The end-effector controller:
# with it TD-MPC2 solved 20-35 % of evaluation episodes after 3000 env steps; with
# pd_joint_delta_pos its rollouts solved none in 2000 steps and 1 / 20 evaluation episodes after
# 5000 (docs/experiments/2026-12-21-pushcube-tdmpc2-controller.md): the small world model must first
# learn how 8-D joint deltas move the hand.
# Training episodes run to the time limit (env.terminate_on_success: false, as ManiSkill's
# ignore_terminations); evaluation still ends an episode on success. Ending training episodes on
# success made standing just outside the goal worth more than entering it (dense reward, γ 0.9):
# 100-episode success fell from 0.87 at 10k env steps to 0.20 at 30k. Running them to the limit,
# three seeds reached 0.83 / 0.94 / 0.88 at 30k (final 0.86 / 0.87 / 0.85;
# docs/experiments/2026-12-22-pushcube-tdmpc2-30k.md,
# "Training episodes to the time limit, 30k env steps"). With 4 MPPI iterations (the default), three
# seeds solved 0.92 / 0.94 / 0.70 of 100 evaluation episodes at 100k env steps (each reached >= 0.90
# on the way; seed 2 swung 0.63-0.96; docs/experiments/2026-12-24-pushcube-tdmpc2.md,
# "Baseline to 100k env steps").
#   bidirpen train --config tune_configs/pushcube_tdmpc2.yaml              # one run
#   bidirpen ablate --config tune_configs/pushcube_tdmpc2.yaml             # the four configurations
base: base.yaml
name: pushcube-tdmpc2
env:
  name: PushCube-v1
  control_mode: pd_ee_delta_pos
  reward_mode: dense
  terminate_on_success: false
  num_envs_per_env_runner: 1
  num_demos: 10
algorithm:
  name: tdmpc2
  gamma: 0.9
  tdmpc2:
    utd_ratio: 0.5
    seed_steps: 2000
    rollout_steps_per_iteration: 500
penalty:
  unused_mode: off_reference
stop:
  env_steps: 100000
evaluation:
  episodes: 100
  interval_env_steps: 10000
  interval_episodes: 20
ablation:
  algorithms: [tdmpc2]
  variants: [baseline, penalty, bidirectional, penalty_bidirectional]
  seeds: [0, 1, 2]
  max_concurrent_trials: 1
