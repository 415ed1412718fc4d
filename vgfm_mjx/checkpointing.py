"""Orbax checkpoints of the whole multi-member train state, with the run's config stored beside it."""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    pass


def _restore_target(leaf) -> jax.ShapeDtypeStruct:
    target = ocp.utils.to_shape_dtype_struct(leaf)
    if getattr(target, 'sharding', None) is None:  # Orbax would otherwise ask for the saved topology's devices
        target = jax.ShapeDtypeStruct(target.shape, target.dtype,
                                      sharding=jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))
    return target


class Checkpointer:
    """One checkpoint per evaluation step under `run_dir/checkpoints/<step>/{state,run}`."""

    def __init__(self, run_dir: str, create: bool = True):
        self.directory = os.path.join(os.path.abspath(run_dir), 'checkpoints')
        if not create and not os.path.isdir(self.directory):
            raise CheckpointError(f'no checkpoints in {run_dir!r} (expected a folder {self.directory})')
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(create=create, max_to_keep=None, enable_async_checkpointing=False),
            item_names=('state', 'run'),
        )

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, states, run_meta: dict) -> None:
        if step in self.manager.all_steps():
            raise CheckpointError(f'checkpoint {step} already exists in {self.directory}; refusing to overwrite it')
        self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(states), run=ocp.args.JsonSave(run_meta)))
        self.manager.wait_until_finished()

    def read_meta(self, step: int) -> dict:
        return self.manager.restore(step, args=ocp.args.Composite(run=ocp.args.JsonRestore()))['run']

    def restore(self, step: int, abstract_states):
        """Restore into the structure/shapes of `abstract_states` (and their shardings; leaves without one go to the
        first local device, so a checkpoint saved with the members split over several devices restores on one);
        a mismatch is a clear CheckpointError."""
        target = jax.tree.map(_restore_target, abstract_states)
        try:
            restored = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f'checkpoint {step} in {self.directory} does not match this configuration '
                f'(network sizes, members or dimensions differ): {str(e)[:400]}'
            ) from None
        return restored['state']

    def close(self) -> None:
        self.manager.close()
