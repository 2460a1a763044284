# PPO penalty + bidirectional on ManiSkill3 PickCube-v1 on ManiSkill's GPU simulator: one
# batched simulator of 1024 sub-envs behind RLlib's vector entry point (env.vectorize: batched),
# the learner on the same GPU. Sizes follow ManiSkill's own state-based PPO baseline (1024 envs,
# rollouts of 50 steps, 32 minibatches, 8 epochs, γ 0.8, dense reward). Needs CUDA: on a machine
# without it validation refuses it (and says what would work). scripts/gpu_check.sh runs it.
#   bidirpen train --config tune_configs/pickcube_ppo_gpu.yaml
# Not run yet on a GPU (no GPU machine was at hand; docs/benchmarks.md, "Batched ManiSkill env").
base: base.yaml
name: pickcube-ppo-gpu
env:
  name: PickCube-v1
  control_mode: pd_joint_delta_pos
  reward_mode: dense
  sim_backend: gpu
  vectorize: batched
  num_envs_per_env_runner: 1024
  num_demos: 20
algorithm:
  name: ppo
  num_gpus_per_learner: 1
  lr: 3.0e-4
  gamma: 0.8
  train_batch_size: 51200
  minibatch_size: 1600
  num_epochs: 8
  hidden_sizes: [256, 256, 256]
  initial_log_std: -1.6
penalty:
  enabled: true
  unused_mode: off_reference
curriculum:
  bidirectional: true
  forward_fraction: 0.5
stop:
  env_steps: 10000000
evaluation:
  episodes: 100
  interval_env_steps: 1000000
