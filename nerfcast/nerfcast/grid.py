"""Multi-resolution hash grid (Instant-NGP / Zip-NeRF) in pure JAX.

Level l has resolution N_l = floor(base * g^l) cells per axis (g chosen so the
last level reaches max_resolution) and (N_l + 1)^3 vertices. When those fit in
the table (size 2^log2_table_size) the level is dense, indexed
x + y (N+1) + z (N+1)^2; otherwise vertices are hashed:
  (x * 1) xor (y * 2654435761) xor (z * 805459861)  mod  table_size
in uint32 arithmetic. Features are trilinearly interpolated from the 8 cell
corners. Zip-NeRF anti-aliasing: each level's feature is multiplied by
erf(1 / sqrt(8 sigma^2 N_l^2)) where sigma is the sample's isotropic std in
grid units ([0, 1]^3), so levels finer than the sample footprint fade out;
multisamples are then averaged.
"""
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

PRIMES = (1, 2654435761, 805459861)


def level_resolutions(num_levels, base_resolution, max_resolution):
  """Per-level resolution (python ints)."""
  if num_levels == 1:
    return [int(base_resolution)]
  growth = np.exp((np.log(max_resolution) - np.log(base_resolution)) / (num_levels - 1))
  return [int(np.floor(base_resolution * growth**l + 1e-6)) for l in range(num_levels)]


def hash_indices(corners, table_size):
  """Spatial hash of integer vertices. corners [..., 3] int32 -> [...] int32 in [0, table_size)."""
  c = corners.astype(jnp.uint32)
  h = (c[..., 0] * jnp.uint32(PRIMES[0])) ^ (c[..., 1] * jnp.uint32(PRIMES[1])) ^ (
      c[..., 2] * jnp.uint32(PRIMES[2]))
  return (h % jnp.uint32(table_size)).astype(jnp.int32)


def vertex_indices(corners, resolutions, table_size):
  """Table row of integer vertices, per level.

  corners [..., L, C, 3] int32 with level l's coordinates in [0, N_l];
  resolutions: L python ints. -> [..., L, C] int32. Dense levels use the
  row-major vertex index, the others the hash.
  """
  n1 = np.asarray(resolutions, np.int64) + 1
  dense = jnp.asarray(n1**3 <= table_size)[:, None]
  n1j = jnp.asarray(n1, jnp.int32)[:, None]
  dense_idx = corners[..., 0] + corners[..., 1] * n1j + corners[..., 2] * (n1j * n1j)
  # Dense-level indices can overflow int32 only for levels that are hashed anyway.
  return jnp.where(dense, dense_idx, hash_indices(corners, table_size))


_CORNER_OFFSETS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int32)


def interpolate(tables, x, resolutions):
  """Trilinear interpolation of all levels. tables [L, T, F], x [P, 3] in [0, 1] -> [P, L, F]."""
  num_levels, table_size, _ = tables.shape
  res = jnp.asarray(resolutions, jnp.float32)[:, None]  # [L, 1]
  xs = jnp.clip(x, 0., 1.)[:, None, :] * res  # [P, L, 3]
  cell = jnp.clip(jnp.floor(xs), 0, res - 1).astype(jnp.int32)
  frac = xs - cell.astype(xs.dtype)
  corners = cell[:, :, None, :] + _CORNER_OFFSETS  # [P, L, 8, 3]
  idx = vertex_indices(corners, resolutions, table_size)  # [P, L, 8]
  idx = idx + jnp.arange(num_levels, dtype=jnp.int32)[:, None] * table_size
  off = jnp.asarray(_CORNER_OFFSETS, frac.dtype)
  w = jnp.prod(jnp.where(off == 1, frac[:, :, None, :], 1. - frac[:, :, None, :]), -1)
  feats = jnp.take(tables.reshape((-1, tables.shape[-1])), idx, axis=0)  # [P, L, 8, F]
  return jnp.sum(w[..., None] * feats.astype(w.dtype), axis=2)


def erf_downweight(stds, resolution):
  """Zip-NeRF's per-level feature scale erf(1/sqrt(8 s^2 N^2)). stds [...] in grid units."""
  denom = jnp.sqrt(8.) * jnp.maximum(stds * resolution, 1e-12)
  return jax.scipy.special.erf(1. / denom)


class HashGrid(nnx.Module):
  """Hash grid returning per-sample features averaged over multisamples."""

  def __init__(self, num_levels, features_per_level, log2_table_size, base_resolution,
               max_resolution, *, init_scale=1e-4, rngs: nnx.Rngs):
    if not 4 <= log2_table_size <= 24:
      raise ValueError(f'HashGrid: log2_table_size={log2_table_size} outside [4, 24]')
    self.resolutions = tuple(level_resolutions(num_levels, base_resolution, max_resolution))
    self.table_size = 2**log2_table_size
    self.features_per_level = features_per_level
    # Only dense levels smaller than the table need fewer rows, but one array keeps it simple.
    self.tables = nnx.Param(jax.random.uniform(
        rngs.params(), (num_levels, self.table_size, features_per_level), jnp.float32,
        -init_scale, init_scale))

  @property
  def num_features(self):
    return len(self.resolutions) * self.features_per_level

  def __call__(self, x, stds=None, compute_dtype=jnp.float32):
    """x [..., M, 3] in [0, 1] (M multisamples), stds [..., M, 1] grid units or None -> [..., C]."""
    lead = x.shape[:-1]
    flat = x.reshape((-1, 3)).astype(jnp.float32)
    feats = interpolate(self.tables[...], flat, self.resolutions)  # [P, L, F]
    feats = feats.reshape(lead + feats.shape[-2:])
    if stds is not None:
      res = jnp.asarray(self.resolutions, jnp.float32)
      feats = feats * erf_downweight(stds.astype(jnp.float32), res)[..., None]
    feats = feats.reshape(lead + (-1,))  # [..., M, L * F]
    return jnp.mean(feats, axis=-2).astype(compute_dtype)
