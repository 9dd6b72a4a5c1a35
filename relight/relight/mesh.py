"""Device mesh and sharding rules for the relight trainer, in one place.

The mesh has two axes:
  'data': data parallelism; each device holds whole scenes of the batch.
  'fsdp': optional fully-sharded data parallelism; the batch is split over it
          too, and parameters / optimizer state are split over it along one
          dimension (so a model too big for one device fits on several).

Rules (everything else in the trainer asks this module):
  batch arrays    [B, ...]  -> B split over ('data', 'fsdp')
  param-like leaf [d0, ...] -> replicated when fsdp == 1; otherwise the
                               largest dimension divisible by the fsdp size
                               (and >= MIN_FSDP_SIZE elements) is split over
                               'fsdp', the rest replicated.
  scalars                   -> replicated
Because the rule depends only on a leaf's shape, Adam's moments (same shapes
as the parameters) and the EMA get the parameters' sharding automatically.
"""
from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)
MIN_FSDP_SIZE = 2 ** 14  # small leaves (biases, norms) stay replicated


def make_mesh(num_devices: int | None = None, fsdp: int = 1, devices=None) -> Mesh:
  """A ('data', 'fsdp') mesh over the first `num_devices` devices (default: all).

  Devices are ordered process by process, so with several hosts each host's
  devices are contiguous along the batch axes (each host loads its own rows).
  """
  devices = list(jax.devices() if devices is None else devices)
  devices.sort(key=lambda d: (d.process_index, d.id))
  num_devices = len(devices) if num_devices is None else int(num_devices)
  if num_devices > len(devices):
    raise ValueError(f"asked for a mesh of {num_devices} devices but only {len(devices)} exist")
  if fsdp < 1 or num_devices % fsdp:
    raise ValueError(f"fsdp={fsdp} must divide the number of devices ({num_devices})")
  grid = np.array(devices[:num_devices], dtype=object).reshape(num_devices // fsdp, fsdp)
  return Mesh(grid, (DATA_AXIS, FSDP_AXIS))


def batch_parallelism(mesh: Mesh) -> int:
  """How many ways the batch dimension is split."""
  return mesh.shape[DATA_AXIS] * mesh.shape[FSDP_AXIS]


def batch_spec(ndim: int) -> P:
  return P(BATCH_AXES, *([None] * (ndim - 1)))


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
  return NamedSharding(mesh, batch_spec(ndim))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def param_spec(shape, fsdp: int) -> P:
  """The partition spec of a parameter-like leaf of `shape` (see module doc)."""
  shape = tuple(shape)
  if fsdp <= 1 or not shape or math.prod(shape) < MIN_FSDP_SIZE:
    return P()
  candidates = [i for i, d in enumerate(shape) if d % fsdp == 0]
  if not candidates:
    return P()
  axis = max(candidates, key=lambda i: (shape[i], -i))
  spec = [None] * len(shape)
  spec[axis] = FSDP_AXIS
  return P(*spec)


def state_shardings(mesh: Mesh, tree):
  """NamedShardings for a pytree of arrays / ShapeDtypeStructs (params, opt state, EMA)."""
  fsdp = mesh.shape[FSDP_AXIS]
  return jax.tree.map(lambda x: NamedSharding(mesh, param_spec(np.shape(x), fsdp)), tree)


def batch_shardings(mesh: Mesh, batch):
  """NamedShardings for a dict (pytree) of batch arrays, all split along axis 0."""
  return jax.tree.map(lambda x: batch_sharding(mesh, np.ndim(x)), batch)


def global_batch(mesh: Mesh, local_batch: dict, global_size: int) -> dict:
  """Assembles each host's rows into global jax Arrays sharded by `batch_sharding`.

  local_batch: arrays [B_local, ...] for this process (B_local = global_size /
  process_count); every process calls this with its own rows, in process order.
  """
  def make(x):
    x = np.asarray(x)
    return jax.make_array_from_process_local_data(
        batch_sharding(mesh, x.ndim), x, (global_size,) + x.shape[1:])
  return jax.tree.map(make, local_batch)
