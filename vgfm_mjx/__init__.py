"""vgfm_mjx: Value-Guided Flow Matching for offline RL on OGBench, compiled end to end in JAX."""

__version__ = '0.1.0'
