"""Demonstrations: optimal reference trajectories generated offline."""
