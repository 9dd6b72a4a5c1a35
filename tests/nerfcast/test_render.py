"""Volume rendering and step functions against brute-force float64 references."""
import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from nerfcast import render
from nerfcast import stepfun


def _quadrature_weights(density, tdist, dir_norm, steps_per_interval=4000):
  """Brute force: w_i = int_{t_i}^{t_i+1} sigma(t) T(t) dt on a fine grid, float64."""
  weights = np.zeros_like(density)
  optical_depth = 0.
  for i in range(len(density)):
    t = np.linspace(tdist[i], tdist[i + 1], steps_per_interval + 1)
    dt = np.diff(t) * dir_norm
    sigma = density[i]
    # Transmittance at the midpoint of each fine step (midpoint rule).
    tau_mid = optical_depth + sigma * (np.cumsum(dt) - 0.5 * dt)
    weights[i] = np.sum(sigma * np.exp(-tau_mid) * dt)
    optical_depth += sigma * np.sum(dt)
  return weights


def test_weights_match_float64_quadrature():
  rng = np.random.default_rng(0)
  for trial in range(3):
    n = 12
    tdist = np.sort(rng.uniform(0.5, 4., n + 1))
    density = rng.uniform(0., 3., n) * (rng.uniform(size=n) > 0.3)
    dirs = rng.normal(size=3)
    dirs *= (0.5 + trial) / np.linalg.norm(dirs)  # non-unit directions scale the path length
    w, alpha, trans = render.compute_alpha_weights(
        jnp.asarray(density, jnp.float32)[None], jnp.asarray(tdist, jnp.float32)[None],
        jnp.asarray(dirs, jnp.float32)[None])
    ref = _quadrature_weights(density, tdist, np.linalg.norm(dirs))
    np.testing.assert_allclose(w[0], ref, atol=2e-6, rtol=1e-4)
    assert float(jnp.sum(w)) <= 1. + 1e-6


def test_weights_sum_at_most_one_and_saturate():
  tdist = jnp.linspace(0., 1., 65)[None]
  for scale in (1e-3, 1., 1e3, 1e6):
    density = jnp.full((1, 64), scale)
    w, _, _ = render.compute_alpha_weights(density, tdist)
    total = float(jnp.sum(w))
    np.testing.assert_allclose(total, -np.expm1(-scale), rtol=1e-5)
    assert total <= 1.
  # Density 1e6: the first interval takes everything.
  np.testing.assert_allclose(w[0, 0], 1., rtol=1e-6)


def test_check_grads_float64():
  with jax.enable_x64(True):
    rng = np.random.default_rng(1)
    tdist = jnp.asarray(np.sort(rng.uniform(0., 3., (2, 9)), -1))
    density = jnp.asarray(rng.uniform(0.1, 2., (2, 8)))
    dirs = jnp.asarray(rng.normal(size=(2, 3)))
    assert density.dtype == jnp.float64

    def fn(density, tdist, dirs):
      w, _, _ = render.compute_alpha_weights(density, tdist, dirs)
      return w
    check_grads(fn, (density, tdist, dirs), order=2, modes=('fwd', 'rev'))

    def depth_fn(density):
      w, _, _ = render.compute_alpha_weights(density, tdist, dirs)
      return render.expected_depth(w, tdist)
    check_grads(depth_fn, (density,), order=1, modes=('rev',))


def test_gradients_exact_at_high_density():
  # d w_0 / d sigma_0 = delta * exp(-sigma_0 delta): exactly 0 (underflow), never NaN.
  tdist = jnp.array([[0., 0.5, 1.]])
  g = jax.jacrev(lambda d: render.compute_alpha_weights(d, tdist)[0])(jnp.array([[1e6, 1e6]]))
  assert bool(jnp.all(jnp.isfinite(g)))
  np.testing.assert_allclose(g, 0., atol=1e-30)
  # Moderate density: matches analytic d/ds [1 - exp(-s d)] = d exp(-s d).
  g = jax.grad(lambda s: render.compute_alpha_weights(jnp.array([[s, 0.]]), tdist)[0][0, 0])(3.)
  np.testing.assert_allclose(g, 0.5 * np.exp(-1.5), rtol=1e-6)


def test_expected_depth_and_background():
  tdist = jnp.array([[1., 2., 3.], [1., 2., 3.]])
  w = jnp.array([[0.25, 0.25], [0., 0.]])
  d = render.expected_depth(w, tdist)
  np.testing.assert_allclose(d, [2.0, 1.0])  # empty ray falls back to its near end
  rgb = render.composite_background(jnp.array([[0.2, 0.2, 0.2], [0., 0., 0.]]), jnp.sum(w, -1),
                                    jnp.array([1., 0.5, 0.]))
  np.testing.assert_allclose(rgb, [[0.7, 0.45, 0.2], [1., 0.5, 0.]])


def test_distortion_matches_brute_force():
  rng = np.random.default_rng(2)
  t = np.sort(rng.uniform(0, 1, (3, 11)), -1)
  w = rng.uniform(0, 1, (3, 10))
  w /= w.sum(-1, keepdims=True)
  m = 0.5 * (t[:, 1:] + t[:, :-1])
  ref = (np.sum(w[:, :, None] * w[:, None, :] * np.abs(m[:, :, None] - m[:, None, :]), (1, 2)) +
         np.sum(w**2 * np.diff(t), -1) / 3)
  np.testing.assert_allclose(stepfun.lossfun_distortion(jnp.asarray(t), jnp.asarray(w)), ref,
                             rtol=1e-5)


def test_outer_measure_and_inverse_cdf():
  rng = np.random.default_rng(3)
  t_env = np.sort(rng.uniform(0, 1, 9))
  t_env[0], t_env[-1] = 0., 1.
  w_env = rng.uniform(0, 1, 8)
  t = np.sort(rng.uniform(0, 1, 6))
  ref = []
  for a, b in zip(t[:-1], t[1:]):
    lo = np.max(np.nonzero(t_env <= a)[0])
    hi = np.min(np.nonzero(t_env >= b)[0])
    ref.append(w_env[lo:hi].sum())
  out = stepfun.outer_measure(jnp.asarray(t)[None], jnp.asarray(t_env)[None],
                              jnp.asarray(w_env)[None])
  np.testing.assert_allclose(out[0], ref, rtol=1e-5)
  u = np.linspace(0.01, 0.99, 7)
  w_norm = w_env / w_env.sum()
  cdf = np.concatenate([[0.], np.cumsum(w_norm)])
  inv = stepfun.invert_cdf(jnp.asarray(u)[None], jnp.asarray(t_env)[None], jnp.asarray(w_norm)[None])
  np.testing.assert_allclose(inv[0], np.interp(u, cdf, t_env), rtol=1e-5, atol=1e-6)
  # Samples of a step function concentrate where its mass is.
  ts = stepfun.sample(None, jnp.array([[0., 0.5, 1.]]), jnp.array([[0., 1.]]), 10, padding=0.)
  assert bool(jnp.all(ts >= 0.5))
