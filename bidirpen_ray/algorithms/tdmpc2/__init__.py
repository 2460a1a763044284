"""TD-MPC2 (Hansen et al. 2024; §VI.D): world model, losses and MPPI planning."""
