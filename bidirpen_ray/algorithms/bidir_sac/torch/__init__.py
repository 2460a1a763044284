"""Torch parts of bidirectional-penalty SAC."""
