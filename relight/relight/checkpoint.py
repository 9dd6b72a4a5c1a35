"""Orbax checkpoints of a training run: arrays (params, optimizer state, EMA,
step) plus a JSON record (stage index, data-iterator state, latent scale, ...).

Saves are asynchronous (the train loop goes on while arrays are written) and
atomic: orbax writes into a temporary folder and renames it when complete, so
a run killed mid-save (kill -9) restores from the previous complete step.
Restoring takes an abstract target whose leaves carry the *current* mesh's
shardings, so a checkpoint written on 8 devices restores onto 4 (or 1).
"""
from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp


def abstract_like(tree, shardings):
  """ShapeDtypeStructs of `tree` (arrays or ShapeDtypeStructs) placed by `shardings`."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


class Checkpointer:
  """A thin CheckpointManager wrapper: `save(step, state, record)` / `restore`."""

  def __init__(self, directory, *, save_every: int, max_to_keep: int = 2, use_async: bool = True):
    self.directory = Path(directory).absolute()
    self.save_every = int(save_every)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, save_interval_steps=max(1, self.save_every),
        enable_async_checkpointing=use_async, create=True)
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def save(self, step: int, state, record: dict, *, force: bool = False) -> bool:
    """Starts saving `state` (a pytree of jax Arrays) and `record` (JSON) at `step`."""
    return self.manager.save(
        int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           record=ocp.args.JsonSave(record)), force=force)

  def restore(self, step: int, abstract_state):
    """(state, record) of `step`, arrays laid out as `abstract_state` says."""
    out = self.manager.restore(
        int(step), args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                           record=ocp.args.JsonRestore()))
    return out["state"], out["record"]

  def restore_record(self, step: int) -> dict:
    return self.manager.restore(int(step), args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"]

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()
