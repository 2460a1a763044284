# PPO with bidirectional penalties and RFCL-style curriculum resets on ManiSkill3 PickCube-v1
# (CPU simulator, state observations, pd_joint_delta_pos, sparse reward).
# Demos: 20 motion-planning demos, generated into .bidirpen/demos on first use.
base: base.yaml
name: pickcube-ppo
env:
  name: PickCube-v1
  control_mode: pd_joint_delta_pos
  reward_mode: sparse
  num_envs_per_env_runner: 4
  num_demos: 20
algorithm:
  name: ppo
  lr: 3.0e-4
  gamma: 0.9
  train_batch_size: 2000
  minibatch_size: 250
  num_epochs: 8
  hidden_sizes: [256, 256]
  # σ ≈ 0.2 and a near-zero mean at the start (also what `auto` picks on ManiSkill tasks): a
  # σ = 1 Gaussian on a [-1, 1] joint-delta box drops the cube from every demo state, so the
  # reverse frontier never gets its first success.
  initial_log_std: -1.6
penalty:
  enabled: true
  unused_mode: off_reference
curriculum:
  bidirectional: true
  forward_fraction: 0.5
stop:
  env_steps: 200000
evaluation:
  episodes: 100
