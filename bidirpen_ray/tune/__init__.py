"""Ray Tune + Optuna search over penalty weights and the ablation grid of Table I."""
