# Shared defaults of every experiment (paper §V): lr 3e-4, γ 0.99, ω_dev 0.7, ω_unused 0.3.
# Other files start with `base: base.yaml` and override only what differs.
seed: 0
algorithm:
  name: ppo
  lr: 3.0e-4
  gamma: 0.99
penalty:
  omega_dev: 0.7
  omega_unused: 0.3
evaluation:
  episodes: 100
  deterministic: true
tracking:
  tracking_uri: sqlite:///mlflow.db
  experiment_name: bidirpen
