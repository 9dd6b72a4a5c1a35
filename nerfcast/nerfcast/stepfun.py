"""Step functions along rays: weights on intervals [t_i, t_{i+1}).

Used for proposal resampling (inverse-CDF sampling of a step function), the
proposal ("interlevel") loss of mip-NeRF 360 (outer-measure bound), and the
distortion loss. All functions are pure and batched over leading axes.
"""
import jax
import jax.numpy as jnp

from nerfcast import math as nmath


def integrate_weights(w):
  """CDF of a step function: [..., N] -> [..., N+1] starting at 0 and ending at exactly 1."""
  cw = jnp.minimum(1., jnp.cumsum(w[..., :-1], axis=-1))
  shape = cw.shape[:-1] + (1,)
  return jnp.concatenate([jnp.zeros(shape, w.dtype), cw, jnp.ones(shape, w.dtype)], -1)


def pad_weights(w, padding):
  """Normalise w to sum 1 and mix in `padding` of the uniform: the CDF is strictly increasing."""
  w = jnp.maximum(w, 0.)
  total = jnp.sum(w, -1, keepdims=True)
  n = w.shape[-1]
  w = jnp.where(total > 0, w / jnp.where(total > 0, total, 1.), 1. / n)
  return (w + padding / n) / (1. + padding)


def invert_cdf(u, t, w):
  """Inverse CDF of the (normalised) step function at u in [0, 1]. u [..., K] -> [..., K].

  Piecewise-linear in the CDF (as jnp.interp), with the bracketing index found
  by broadcast comparison: O(K N) but tiny and fast to compile for N ~ 64.
  """
  cw = integrate_weights(w)
  n = w.shape[-1]
  idx = jnp.clip(jnp.sum(cw[..., None, :] <= u[..., :, None], -1) - 1, 0, n - 1)
  c0 = jnp.take_along_axis(cw, idx, -1)
  c1 = jnp.take_along_axis(cw, idx + 1, -1)
  t0 = jnp.take_along_axis(t, idx, -1)
  t1 = jnp.take_along_axis(t, idx + 1, -1)
  frac = jnp.clip(nmath.safe_div(u - c0, c1 - c0), 0., 1.)
  return t0 + frac * (t1 - t0)


def sample(rng, t, w, num_samples, single_jitter=True, padding=0.01, jitter=None):
  """Samples from the step function (t [..., N+1], w [..., N]) -> [..., num_samples] sorted.

  Without rng or jitter: the deterministic centres (k + 0.5) / K of the CDF.
  Otherwise stratified: u_k = (k + jitter_k) / K with jitter in [0, 1), drawn
  from rng (one offset per ray when single_jitter) unless given as `jitter`
  ([..., 1] or [..., K], lets a caller draw all its noise at once).
  """
  shape = t.shape[:-1] + (num_samples,)
  if jitter is None and rng is not None:
    jshape = t.shape[:-1] + ((1,) if single_jitter else (num_samples,))
    jitter = jax.random.uniform(rng, jshape, t.dtype)
  if jitter is None:
    jitter = 0.5
  u = jnp.broadcast_to((jnp.arange(num_samples, dtype=t.dtype) + jitter) / num_samples, shape)
  return invert_cdf(u, t, pad_weights(w, padding))


def sample_intervals(rng, t, w, num_samples, single_jitter=True, padding=0.01, domain=(0., 1.),
                     jitter=None):
  """Interval endpoints [..., num_samples+1] whose centres are samples of the step function."""
  c = sample(rng, t, w, num_samples, single_jitter, padding, jitter)
  mid = 0.5 * (c[..., 1:] + c[..., :-1])
  first = 2. * c[..., :1] - mid[..., :1]
  last = 2. * c[..., -1:] - mid[..., -1:]
  out = jnp.concatenate([first, mid, last], -1)
  return jnp.clip(out, *domain)


def outer_measure(t, t_env, w_env):
  """Mass of (t_env, w_env) on the smallest union of its intervals covering each [t_i, t_i+1].

  t [..., N+1], t_env [..., M+1], w_env [..., M] -> [..., N].
  """
  m = w_env.shape[-1]
  cw = jnp.concatenate([jnp.zeros_like(w_env[..., :1]), jnp.cumsum(w_env, -1)], -1)
  # searchsorted(side='right') - 1 and searchsorted(side='left') by counting.
  lo = jnp.clip(jnp.sum(t_env[..., None, :] <= t[..., :-1, None], -1) - 1, 0, m)
  hi = jnp.clip(jnp.sum(t_env[..., None, :] < t[..., 1:, None], -1), 0, m)
  return jnp.take_along_axis(cw, hi, -1) - jnp.take_along_axis(cw, lo, -1)


def lossfun_outer(t, w, t_env, w_env, eps=1e-7):
  """mip-NeRF 360 proposal loss: penalise w exceeding the env's outer measure. -> [..., N]."""
  w_outer = outer_measure(t, t_env, w_env)
  return jnp.maximum(0., w - w_outer)**2 / (w + eps)


def lossfun_distortion(t, w):
  """mip-NeRF 360 distortion loss in O(N): sum_ij w_i w_j |m_i - m_j| + sum_i w_i^2 d_i / 3.

  t [..., N+1], w [..., N] -> [...].
  """
  m = 0.5 * (t[..., 1:] + t[..., :-1])
  d = t[..., 1:] - t[..., :-1]
  w_cum = jnp.cumsum(w, -1)
  wm_cum = jnp.cumsum(w * m, -1)
  # sum_{i,j} w_i w_j |m_i - m_j| = 2 sum_i w_i (m_i W_{<i} - (wm)_{<i}), m sorted.
  inter = 2. * jnp.sum(w * (m * (w_cum - w) - (wm_cum - w * m)), -1)
  intra = jnp.sum(w**2 * d, -1) / 3.
  return inter + intra
