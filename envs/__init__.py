"""MJX ports of OGBench environments (work in progress; see docs/parity.md).

Stands on its own: nothing here imports vgfm_mjx. Present so far: the functional interface
(`envs.interface`), OGBench's IK controller in JAX (`envs.controllers`), the shared manipulation
machinery (`envs.manipspace`) and the cube family (`envs.cube`). Not yet registered as an evaluation
backend: one-step parity with OGBench does not hold yet (docs/parity.md).
"""
