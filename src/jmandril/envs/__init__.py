"""Environments: `spriteworld` (the paper's main experiment)."""
