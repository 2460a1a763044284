# The RFCL recipe (Tao et al. 2024) on ManiSkill3 PickCube-v1, CPU simulator: BidirRLPD (SAC +
# LayerNorm critic ensemble + 50/50 demo/online batches) with sparse reward, penalties and
# reverse/forward curriculum resets from 5 motion-planning demos (generated on first use).
# Sizes from RFCL's ManiSkill configs (batch 256, lr 3e-4, tau 0.005, no entropy backup, 2 critics
# as its wall-time setting), except the controller, the network and UTD: those of
# pushcube_rlpd.yaml, measured on both tasks (below; docs/experiments/2026-12-22-pushcube-rlpd.md
# and docs/experiments/2026-12-22-pickcube-rlpd.md, "Summary").
#   bidirpen train --config tune_configs/pickcube_rlpd.yaml
#   bidirpen ablate --config tune_configs/pickcube_rlpd.yaml   # the ablation section below
base: base.yaml
name: pickcube-rlpd
env:
  name: PickCube-v1
  # The end-effector controller, not pd_joint_delta_pos (as pushcube_rlpd.yaml).
  # penalty_bidirectional, seeds 0 and 1, uninterrupted: reverse stage over at 82-83k env steps,
  # first 20-episode evaluation >= 90 % at 190k (~150 min of training on one core each), final
  # 96 / 100 and 97 / 100 at 200k (docs/experiments/2026-12-22-pickcube-rlpd.md,
  # "Second run: seeds 0 and 1 to 200k, uninterrupted (2026-12-23)"). Until
  # 2026-12-23 this file kept the joint controller, [256]x3 and UTD 0.5 (RFCL's wall-time
  # setting), with no PickCube result on record.
  control_mode: pd_ee_delta_pos
  reward_mode: sparse
  num_envs_per_env_runner: 4
  num_demos: 5
algorithm:
  name: rlpd
  gamma: 0.9
  # With UTD 1: pushcube_rlpd.yaml's measured trade (docs/method.md "RLPD", "Network and UTD").
  hidden_sizes: [256, 256]
  sac:
    actor_lr: 3.0e-4
    critic_lr: 3.0e-4
    alpha_lr: 3.0e-4
    # RFCL starts α at 1.0; at UTD 0.5 Adam needs ~10k updates to bring it down, and until then
    # σ ≈ 1 (pre-tanh) makes every action nearly random. PushCube seed 0, reverse frontier
    # (mean t_i/T_i): 0.588 at 10k steps from α = 0.02, 0.70 at 7k from 0.1, 0.725 at 4.8k from
    # 1.0 -- where a never-updated policy gets it (0.713-0.725 at 8k;
    # docs/experiments/2026-12-16-pushcube-rlpd-joint-controller.md, "Runs A-G").
    initial_alpha: 0.02
    target_entropy: auto      # -|A|/2 on continuous actions
    tau: 0.005
    train_batch_size: 256
    replay_capacity: 1000000
    learning_starts: 1000
  rlpd:
    critic_ensemble_size: 2
    critic_subset_size: 2
    demo_fraction: 0.5
    utd_ratio: 1.0
    actor_update_every: 1
    backup_entropy: false
    # §VI.B's distillation term (β · demo-row NLL, location only). 0 is RFCL's actor loss: on
    # PushCube it left the actor at its initial mean (|tanh μ| ≈ 0 on demo states after 12k
    # steps) and the reverse frontier where a never-updated policy gets it
    # (docs/experiments/2026-12-16-pushcube-rlpd-joint-controller.md, "What the runs say").
    distill_weight: 1.0
penalty:
  enabled: true
  unused_mode: off_reference
curriculum:
  bidirectional: true
  # RFCL's two stages: reverse starts until 90 % of the demos are solved from their first
  # state, then forward (PLR) starts with the stage-1 replay as offline data.
  schedule: staged
  reverse:
    step_size: 4          # RFCL's reverse_step_size (its ManiSkill3 configs)
stop:
  env_steps: 200000
evaluation:
  episodes: 100
  interval_env_steps: 10000   # learning curve: 20 episodes each (steps/minutes to 90 %)
  interval_episodes: 20
ablation:
  algorithms: [rlpd]
  variants: [penalty_bidirectional, baseline]
  seeds: [0, 1, 2]
  max_concurrent_trials: 1
