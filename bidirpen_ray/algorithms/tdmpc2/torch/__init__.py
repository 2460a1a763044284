"""TD-MPC2 torch parts: RL module and learner."""
