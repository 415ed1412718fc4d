"""MJX ports of OGBench environments (see docs/parity.md for what agrees with OGBench, and how well).

Stands on its own: nothing here imports vgfm_mjx. `envs.registry.make(env_id)` builds a port;
`envs.interface` is the functional interface (`reset(key)`, `step(state, action)`), `envs.controllers`
OGBench's IK controller in JAX, `envs.physics` C MuJoCo's implicitfast step, `envs.manipspace` the shared
manipulation machinery, `envs.cube` the cube family, and `envs.parity` the parity measurements.
"""
