"""safe_* math and coordinates against numpy / analytic references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfcast import coord
from nerfcast import math as nmath


def _finite(x):
  return bool(jnp.all(jnp.isfinite(x)))


@pytest.mark.parametrize('fn,ref,xs', [
    (nmath.safe_exp, np.exp, [-3., 0., 2.5]),
    (nmath.safe_log, np.log, [1e-3, 1., 7.]),
    (nmath.safe_sqrt, np.sqrt, [1e-4, 1., 9.]),
    (nmath.safe_arccos, np.arccos, [-0.5, 0., 0.9]),
])
def test_safe_fns_match_numpy_in_range(fn, ref, xs):
  x = np.array(xs, np.float32)
  np.testing.assert_allclose(fn(jnp.asarray(x)), ref(x.astype(np.float64)), rtol=1e-5, atol=1e-6)
  # Derivative in range equals the analytic one (via central differences in float64).
  g = jax.vmap(jax.grad(fn))(jnp.asarray(x))
  h = 1e-7
  fd = (ref(x.astype(np.float64) + h) - ref(x.astype(np.float64) - h)) / (2 * h)
  np.testing.assert_allclose(g, fd, rtol=2e-3)


@pytest.mark.parametrize('fn,xs', [
    (nmath.safe_exp, [1e3, 88.9, -1e3]),
    (nmath.safe_log, [0., -1., 1e-45]),
    (nmath.safe_sqrt, [0., -1., 1e-30]),
    (nmath.safe_arccos, [1., -1., 2.]),
])
def test_safe_fns_finite_at_edges(fn, xs):
  x = jnp.array(xs, jnp.float32)
  assert _finite(fn(x))
  assert _finite(jax.vmap(jax.grad(fn))(x))


def test_safe_div():
  n = jnp.array([1., 2., 3.])
  d = jnp.array([2., 0., 1e-40])
  out = nmath.safe_div(n, d)
  np.testing.assert_allclose(out, [0.5, 0., 0.])
  g = jax.grad(lambda d: jnp.sum(nmath.safe_div(n, d)))(d)
  assert _finite(g)
  np.testing.assert_allclose(g[0], -1. / 4.)


def test_safe_normalize_zero_and_unit():
  x = jnp.array([[3., 4., 0.], [0., 0., 0.], [1e-9, 0., 0.]])
  out = nmath.safe_normalize(x)
  np.testing.assert_allclose(out[0], [0.6, 0.8, 0.], rtol=1e-6)
  np.testing.assert_allclose(out[1], 0.)
  assert float(jnp.max(jnp.abs(out[2]))) < 1e-2  # below the norm floor: shrinks towards 0
  jac = jax.jacfwd(lambda v: nmath.safe_normalize(v))(jnp.zeros(3))
  assert _finite(jac)
  # bf16 input is normalised in float32 and cast back.
  xb = jnp.array([[1e-3, 2e-3, 0.]], jnp.bfloat16)
  ob = nmath.safe_normalize(xb)
  assert ob.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(ob, np.float32), [[0.4472, 0.8944, 0.]], atol=1e-2)


def test_orthonormal_basis():
  d = jax.random.normal(jax.random.PRNGKey(0), (100, 3))
  d = d.at[0].set(jnp.array([1., 0., 0.])).at[1].set(jnp.array([0., 1., 0.]))
  d = nmath.safe_normalize(d)
  u, v = nmath.orthonormal_basis(d)
  for a, b in ((u, v), (u, d), (v, d)):
    np.testing.assert_allclose(jnp.sum(a * b, -1), 0., atol=1e-6)
  np.testing.assert_allclose(jnp.linalg.norm(u, axis=-1), 1., rtol=1e-6)
  np.testing.assert_allclose(jnp.linalg.norm(v, axis=-1), 1., rtol=1e-6)


def test_contract_analytic():
  x = jnp.array([[0.5, 0., 0.], [2., 0., 0.], [0., 0., -4.], [1e8, 0., 0.]])
  out = coord.contract(x)
  # |x| <= 1 unchanged; else radius 2 - 1/|x| along x/|x|.
  np.testing.assert_allclose(out, [[0.5, 0, 0], [1.5, 0, 0], [0, 0, -1.75], [2., 0, 0]], rtol=1e-6)


def test_contract_std_scale_matches_jacobian_determinant():
  pts = jax.random.normal(jax.random.PRNGKey(1), (20, 3)) * 3.
  jac = jax.vmap(jax.jacfwd(coord.contract))(pts)
  det = np.abs(np.linalg.det(np.asarray(jac, np.float64)))
  np.testing.assert_allclose(coord.contract_std_scale(pts)[:, 0], det**(1. / 3.), rtol=1e-4)


def test_intersect_box_brute_force():
  rng = np.random.default_rng(0)
  o = rng.uniform(-3, 3, (50, 3)).astype(np.float32)
  d = rng.normal(size=(50, 3)).astype(np.float32)
  d[0] = [1., 0., 0.]  # axis-aligned: zero components
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  t_in, t_out = coord.intersect_box(jnp.asarray(o), jnp.asarray(d), (-1,) * 3, (1,) * 3)
  ts = np.linspace(-10, 10, 20001)
  pts = o[:, None, :] + ts[None, :, None] * d[:, None, :]
  inside = np.all(np.abs(pts) <= 1, -1)
  for i in range(50):
    if inside[i].any():
      np.testing.assert_allclose(t_in[i, 0], ts[inside[i]].min(), atol=2e-3)
      np.testing.assert_allclose(t_out[i, 0], ts[inside[i]].max(), atol=2e-3)
    else:
      assert t_out[i, 0] < t_in[i, 0] + 2e-3


def test_spacing_roundtrip_and_multisample_geometry():
  t = jnp.array([0.1, 0.7, 1., 3., 50.])
  fn, inv = coord.spacing_fns('inverse')
  np.testing.assert_allclose(inv(fn(t)), t, rtol=1e-5)
  o = jnp.zeros((1, 3))
  d = jnp.array([[0., 0., 1.]])
  tdist = jnp.array([[1., 2.]])
  means, stds = coord.multisample(o, d, jnp.array([[0.1]]), tdist, 6, 0.7, 0.5)
  # Along-ray positions evenly spread in the interval; lateral radius 0.7 r t; centroid on axis.
  np.testing.assert_allclose(means[0, 0, :, 2], 1. + (np.arange(6) + 0.5) / 6, rtol=1e-6)
  np.testing.assert_allclose(jnp.linalg.norm(means[0, 0, :, :2], axis=-1),
                             0.7 * 0.1 * means[0, 0, :, 2], rtol=1e-5)
  np.testing.assert_allclose(jnp.mean(means[0, 0, :, :2], 0), 0., atol=1e-6)
  np.testing.assert_allclose(stds[0, 0, :, 0], 0.5 * 0.1 * means[0, 0, :, 2], rtol=1e-6)
