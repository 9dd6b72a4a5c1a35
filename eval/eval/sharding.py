"""Device mesh, mesh axes and sharding rules of every trainer, in one place.

relight's trainer (`relight.mesh` is this module) and nerfcast's trainer and renderer
take every mesh and every NamedSharding from here. The mesh has two axes, and
a third where a scene's views are split:
  'data': data parallelism; each device holds whole examples (scenes, rays).
  'fsdp': fully-sharded data parallelism; the batch is split over it too, and
          parameter-like leaves (params, EMA, Adam moments) are split over it
          along one dimension, so a model too big for one device fits on several.
  'views' (only when views > 1; the innermost axis, so a view group stays on one
          host): a scene's frames are split over it. The UNet's convolutions
          and MLPs are per view, so XLA keeps their activations split; the 3D
          attention gathers every view's keys and values (relight.attention).
          One scene's activations then fit a chip they do not fit whole.

Rules:
  batch arrays    [B, ...]  -> B split over ('data', 'fsdp')
                  [B, N, ...] on a mesh with 'views' -> also N split over 'views'
  param-like leaf [d0, ...] -> replicated when fsdp == 1; otherwise the largest
                               dimension divisible by the fsdp size (leaves of
                               >= MIN_FSDP_SIZE elements only) is split over
                               'fsdp', the rest replicated.
  scalars, rng keys         -> replicated
Because the rule depends only on a leaf's shape, Adam's moments (same shapes as
the parameters) and the EMA get the parameters' sharding automatically.

`devices` may be abstract: the TPU devices of
`jax.experimental.topologies.get_topology_desc(...)` build a mesh that programs are
compiled for without the hardware (relight.sizing).
"""
from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
VIEWS_AXIS = "views"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)
MIN_FSDP_SIZE = 2 ** 14  # small leaves (biases, norms) stay replicated


def make_mesh(num_devices: int | None = None, fsdp: int = 1, devices=None, views: int = 1) -> Mesh:
  """A ('data', 'fsdp') mesh over the first `num_devices` devices (default: all);
  ('data', 'fsdp', 'views') when views > 1.

  Devices are ordered process by process, so with several hosts each host's
  devices are contiguous along the batch axes (each host loads its own rows).
  """
  devices = list(jax.devices() if devices is None else devices)
  devices.sort(key=lambda d: (d.process_index, d.id))
  num_devices = len(devices) if num_devices is None else int(num_devices)
  if not 1 <= num_devices <= len(devices):
    raise ValueError(f"asked for a mesh of {num_devices} devices but {len(devices)} are available")
  if fsdp < 1 or num_devices % fsdp:
    raise ValueError(f"fsdp={fsdp} must divide the number of devices ({num_devices})")
  if views < 1 or num_devices % (fsdp * views):
    raise ValueError(f"fsdp={fsdp} x views={views} must divide the number of devices ({num_devices})")
  split = (views,) if views > 1 else ()  # no 'views' axis unless the views are split
  grid = np.array(devices[:num_devices], dtype=object).reshape(num_devices // (fsdp * views), fsdp, *split)
  return Mesh(grid, BATCH_AXES + (VIEWS_AXIS,) * len(split))


def views_parallelism(mesh) -> int:
  """How many ways a scene's views are split (1 without a 'views' axis)."""
  return mesh.shape[VIEWS_AXIS] if VIEWS_AXIS in (mesh.axis_names or ()) else 1


def batch_parallelism(mesh: Mesh) -> int:
  """How many ways the batch dimension is split."""
  return math.prod(mesh.shape[a] for a in BATCH_AXES)


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
  n = batch_parallelism(mesh)
  if batch_size % n:
    raise ValueError(f"batch_size={batch_size} is not divisible by the mesh's batch parallelism "
                     f"{n} ({dict(mesh.shape)})")


def batch_spec(ndim: int | None = None, views: bool = False) -> P:
  """Leading axis over the batch axes; with `views`, the second (views) over 'views';
  the others (any number) replicated."""
  return P(BATCH_AXES, VIEWS_AXIS) if views else P(BATCH_AXES)


def batch_sharding(mesh: Mesh, ndim: int | None = None) -> NamedSharding:
  """Arrays [B, ...]; on a mesh with 'views', arrays [B, N, ...] (ndim >= 2) split N too."""
  views = views_parallelism(mesh) > 1 and (ndim is None or ndim >= 2)
  return NamedSharding(mesh, batch_spec(ndim, views=views))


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
  """NamedShardings for a dict (pytree) of batch arrays, all split along axis 0
  (and along axis 1, the views, on a mesh with 'views')."""
  return jax.tree.map(lambda x: batch_sharding(mesh, len(np.shape(x))), batch)


def local_batch_slice(global_batch_size: int) -> slice:
  """Which rows of a global batch this host loads (hosts split it in process order)."""
  n_proc, proc = jax.process_count(), jax.process_index()
  if global_batch_size % n_proc:
    raise ValueError(f"batch_size={global_batch_size} is not divisible by {n_proc} processes")
  local = global_batch_size // n_proc
  return slice(proc * local, (proc + 1) * local)


def global_batch(mesh: Mesh, local_batch: dict, global_size: int | None = None) -> dict:
  """Assembles each host's rows into global jax Arrays split along axis 0.

  local_batch: arrays [B_local, ...] for this process (B_local = global_size /
  process_count); every process calls this with its own rows, in process order.
  """
  def make(x):
    x = np.asarray(x)
    shape = None if global_size is None else (global_size,) + x.shape[1:]
    return jax.make_array_from_process_local_data(batch_sharding(mesh, x.ndim), x, shape)
  return jax.tree.map(make, local_batch)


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
  """A batch every process holds in full (e.g. render rays) -> global arrays split along axis 0."""
  sharding = batch_sharding(mesh)
  return {k: _global_from_host(v, sharding) for k, v in batch.items()}


def to_host(tree):
  """Global arrays -> numpy on every process (gathered across processes if sharded)."""
  if jax.process_count() == 1:
    return jax.device_get(tree)
  from jax.experimental import multihost_utils
  return multihost_utils.process_allgather(tree, tiled=True)
