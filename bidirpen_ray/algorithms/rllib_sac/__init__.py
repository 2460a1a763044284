"""RLlib's own SAC, unmodified: the stock reference row of the ManiSkill benchmarks."""
