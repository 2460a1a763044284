"""RLlib algorithms and callbacks (new API stack)."""
