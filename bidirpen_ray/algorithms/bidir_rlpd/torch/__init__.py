"""Torch parts of RLPD: the LayerNorm critic-ensemble RL module and the UTD learner."""
