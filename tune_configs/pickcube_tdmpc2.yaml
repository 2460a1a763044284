# TD-MPC2 (Hansen et al. 2024; §VI.D) on ManiSkill3 PickCube-v1, state observations, CPU
# simulator, the small CPU model (docs/method.md "TD-MPC2"); PickCube is to be reported at 200k
# env steps. The settings PushCube-v1 was measured with (tune_configs/pushcube_tdmpc2.yaml): the
# end-effector controller, the dense reward, γ 0.9, UTD 0.5, and training episodes run to the
# time limit (env.terminate_on_success: false; evaluation still ends an episode on success).
# Not measured on PickCube yet (docs/experiments/2026-12-24-pushcube-tdmpc2.md,
# "PickCube-v1 to 200k: started, lost"): a 200k-step trial is about 6.5 hours of one core here (8.5
# env steps/s over a first trial's first 15.5k steps, its 2000 faster uniform seed steps included),
# so it runs across sessions with `--resume`.
#   bidirpen train --config tune_configs/pickcube_tdmpc2.yaml              # one run
#   bidirpen ablate --config tune_configs/pickcube_tdmpc2.yaml             # the four configurations
base: pushcube_tdmpc2.yaml
name: pickcube-tdmpc2
env:
  name: PickCube-v1
stop:
  env_steps: 200000
evaluation:
  interval_env_steps: 20000
