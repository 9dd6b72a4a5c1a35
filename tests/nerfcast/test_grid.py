"""Hash grid against independent numpy / scipy references."""
import jax
import jax.numpy as jnp
import numpy as np
import scipy.interpolate
import scipy.special
from flax import nnx

from nerfcast import grid


def _numpy_hash(ix, iy, iz, table_size):
  h = (int(ix) * 1) ^ (int(iy) * 2654435761) ^ (int(iz) * 805459861)
  return (h & 0xFFFFFFFF) % table_size


def _numpy_trilinear(values_at, x, res):
  """Direct trilinear evaluation; values_at(i, j, k) gives a vertex feature vector."""
  out = []
  for p in x:
    s = np.clip(p, 0, 1) * res
    c = np.minimum(np.floor(s).astype(int), res - 1)
    f = s - c
    acc = 0.
    for di in (0, 1):
      for dj in (0, 1):
        for dk in (0, 1):
          wt = ((f[0] if di else 1 - f[0]) * (f[1] if dj else 1 - f[1]) *
                (f[2] if dk else 1 - f[2]))
          acc = acc + wt * values_at(c[0] + di, c[1] + dj, c[2] + dk)
    out.append(acc)
  return np.array(out)


def test_dense_level_matches_scipy_trilinear():
  res, table_size, feats = 6, 2**12, 2  # 7^3 = 343 vertices <= table: dense, no collisions
  rng = np.random.default_rng(0)
  table = rng.normal(size=(table_size, feats)).astype(np.float32)
  n1 = res + 1
  vertex = np.zeros((n1, n1, n1, feats), np.float32)
  for i in range(n1):
    for j in range(n1):
      for k in range(n1):
        vertex[i, j, k] = table[i + j * n1 + k * n1 * n1]
  axis = np.linspace(0, 1, n1)
  interp = scipy.interpolate.RegularGridInterpolator((axis, axis, axis), vertex, method='linear')
  x = rng.uniform(0, 1, (200, 3))
  x[0] = [1., 1., 1.]
  x[1] = [0., 0.5, 1.]
  out = grid.interpolate(jnp.asarray(table)[None], jnp.asarray(x, jnp.float32), [res])
  np.testing.assert_allclose(out[:, 0], interp(x), rtol=1e-5, atol=1e-5)


def test_hashed_level_matches_numpy_hash():
  res, table_size, feats = 40, 2**12, 2  # 41^3 > 4096: hashed
  rng = np.random.default_rng(1)
  table = rng.normal(size=(table_size, feats)).astype(np.float32)
  x = rng.uniform(0, 1, (50, 3))
  ref = _numpy_trilinear(lambda i, j, k: table[_numpy_hash(i, j, k, table_size)], x, res)
  out = grid.interpolate(jnp.asarray(table)[None], jnp.asarray(x, jnp.float32), [res])
  np.testing.assert_allclose(out[:, 0], ref, rtol=1e-5, atol=1e-5)
  # Large coordinates: the uint32 wrap-around must match Python's modular arithmetic.
  corners = np.array([[123456, 7890, 4242], [2**20, 3, 2**19]], np.int32)
  got = grid.hash_indices(jnp.asarray(corners), table_size)
  np.testing.assert_array_equal(got, [_numpy_hash(*c, table_size) for c in corners])


def test_hash_grid_levels_and_erf_downweighting():
  g = grid.HashGrid(3, 2, 12, 4, 32, init_scale=1., rngs=nnx.Rngs(0))
  assert g.resolutions == (4, 11, 32)
  tables = np.asarray(g.tables[...])
  rng = np.random.default_rng(2)
  x = rng.uniform(0, 1, (5, 2, 3)).astype(np.float32)  # 5 samples x 2 multisamples
  stds = np.full((5, 2, 1), 0.02, np.float32)
  out = np.asarray(g(jnp.asarray(x), jnp.asarray(stds)))
  ref = []
  for l, res in enumerate(g.resolutions):
    n1 = res + 1
    if n1**3 <= 2**12:
      at = lambda i, j, k, l=l, n1=n1: tables[l][i + j * n1 + k * n1 * n1]
    else:
      at = lambda i, j, k, l=l: tables[l][_numpy_hash(i, j, k, 2**12)]
    lvl = _numpy_trilinear(at, x.reshape(-1, 3), res).reshape(5, 2, 2)
    scale = scipy.special.erf(1. / np.sqrt(8 * (0.02 * res)**2))
    ref.append((lvl * scale).mean(1))
  np.testing.assert_allclose(out, np.concatenate(ref, -1), rtol=1e-4, atol=1e-5)
  # A wide footprint switches fine levels off; a point sample keeps them.
  w = grid.erf_downweight(jnp.array([0., 1.]), 128)
  np.testing.assert_allclose(w, [1., scipy.special.erf(1 / np.sqrt(8 * 128.**2))], rtol=1e-5)


def test_grid_gradients_finite_and_local():
  g = grid.HashGrid(2, 2, 12, 4, 8, rngs=nnx.Rngs(0))
  gd, state = nnx.split(g)
  x = jnp.array([[[0.43, 0.37, 0.61]]])  # not on a vertex of either level
  grads = jax.grad(lambda s: jnp.sum(nnx.merge(gd, s)(x)))(state)
  gt = np.asarray(grads['tables'][...])
  assert np.all(np.isfinite(gt))
  # Only the 8 corners of each level's cell receive gradient; weights sum to 1 per level.
  assert (np.abs(gt).sum(-1) > 0).sum(-1).tolist() == [8, 8]
  np.testing.assert_allclose(gt[..., 0].sum(-1), 1., rtol=1e-5)
