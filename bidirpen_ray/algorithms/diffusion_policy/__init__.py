"""Diffusion Policy (Chi et al. 2023; §VI.C) on RLlib's new API stack: ``--algo dp``."""
