"""Mesh axes and sharding rules for nerfcast, in one place.

Data parallelism only: the ray batch is split over the 'data' mesh axis (one
slice per device), parameters and optimizer state are replicated. Every jitted
function in train.py / render_cli.py takes its in/out shardings from here.
"""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(num_devices: int | None = None) -> Mesh:
  """A 1-D mesh over the first `num_devices` devices (all by default)."""
  devices = jax.devices()
  if num_devices is not None:
    if not 1 <= num_devices <= len(devices):
      raise ValueError(f"num_devices={num_devices} but {len(devices)} devices are available")
    devices = devices[:num_devices]
  return Mesh(np.asarray(devices).reshape(-1), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  """Sharding of parameters, optimizer state, rng keys and scalars."""
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Sharding of ray-batch leaves [R, ...]: the leading ray axis over 'data'."""
  return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
  n = mesh.devices.size
  if batch_size % n:
    raise ValueError(f"batch_size={batch_size} is not divisible by the {n} devices of the mesh")


def local_batch_slice(global_batch_size: int) -> slice:
  """Which rays of a global batch this host loads (hosts split it in process order)."""
  n_proc, proc = jax.process_count(), jax.process_index()
  if global_batch_size % n_proc:
    raise ValueError(f"batch_size={global_batch_size} is not divisible by {n_proc} processes")
  local = global_batch_size // n_proc
  return slice(proc * local, (proc + 1) * local)


def shard_batch(local_batch: dict, mesh: Mesh) -> dict:
  """Host-local numpy ray batch -> global jax arrays sharded over 'data'."""
  sharding = batch_sharding(mesh)
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local_batch.items()}


def _global_from_host(x, sharding: NamedSharding):
  """One global array from a host value every process holds in full (multi-process safe)."""
  if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
    impl = jax.random.key_impl(x)
    return jax.random.wrap_key_data(_global_from_host(jax.random.key_data(x), sharding), impl=impl)
  x = np.asarray(x)
  return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def replicate(tree, mesh: Mesh):
  """Places a pytree of arrays replicated on every device of the mesh.

  With several processes, device_put cannot target devices of other hosts: every process
  holds the same values, so each builds its own replicas of one global array."""
  sharding = replicated(mesh)
  if jax.process_count() == 1:
    return jax.device_put(tree, sharding)
  return jax.tree.map(lambda x: _global_from_host(x, sharding), tree)


def shard_full_batch(batch: dict, mesh: Mesh) -> dict:
  """A batch every process holds in full (e.g. render rays) -> global arrays over 'data'."""
  sharding = batch_sharding(mesh)
  return {k: _global_from_host(v, sharding) for k, v in batch.items()}


def to_host(tree):
  """Global arrays -> numpy on every process (gathered across processes if sharded)."""
  if jax.process_count() == 1:
    return jax.device_get(tree)
  from jax.experimental import multihost_utils
  return multihost_utils.process_allgather(tree, tiled=True)
