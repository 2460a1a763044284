"""PPO-Lagrangian baseline (§VI.A)."""
