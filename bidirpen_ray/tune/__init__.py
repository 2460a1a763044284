"""Ray Tune + Optuna search over penalty weights and the Table I ablation grid (DESIGN.md)."""
