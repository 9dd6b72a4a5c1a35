"""Volume rendering of piecewise-constant densities.

The optical depth of interval i is  tau_i = sigma_i * (t_{i+1} - t_i) * |d|.
alpha_i = -expm1(-tau_i) and T_i = exp(-sum_{j<i} tau_j) are both computed
from the log-space transmittance (cumulative optical depth), never as a
product of (1 - alpha) factors, so
  * sum_i w_i = 1 - exp(-sum_i tau_i) <= 1 exactly (up to rounding),
  * at very high densities (1e6) alpha -> 1 and T -> 0 with exact, finite
    derivatives (d alpha / d tau = exp(-tau) underflows to 0, not NaN).
Rendering always runs in float32 (or float64 when given float64), whatever the
compute dtype of the networks.
"""
import jax.numpy as jnp

from nerfcast import math as nmath


def _upcast(x):
  x = jnp.asarray(x)
  return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def compute_alpha_weights(density, tdist, dirs=None):
  """Weights of each interval. density [..., N], tdist [..., N+1], dirs [..., 3] or None.

  Returns weights, alpha, transmittance (before each interval), all [..., N].
  """
  density = jnp.maximum(_upcast(density), 0.)
  tdist = _upcast(tdist)
  delta = jnp.maximum(tdist[..., 1:] - tdist[..., :-1], 0.)
  if dirs is not None:
    delta = delta * jnp.linalg.norm(_upcast(dirs), axis=-1, keepdims=True)
  tau = density * delta
  log_trans = -jnp.concatenate([jnp.zeros_like(tau[..., :1]), jnp.cumsum(tau[..., :-1], -1)], -1)
  trans = jnp.exp(log_trans)
  alpha = -jnp.expm1(-tau)
  return alpha * trans, alpha, trans


def expected(weights, values):
  """sum_i w_i v_i. weights [..., N], values [..., N, C] -> [..., C]."""
  return jnp.sum(weights[..., None] * _upcast(values), axis=-2)


def expected_depth(weights, tdist, acc_floor=1e-6):
  """Expected termination distance given that the ray terminates, clipped to the ray's span.

  weights [..., N], tdist [..., N+1] -> [...]. Rays with acc < acc_floor fall
  back smoothly towards their near end (the floor caps the 1/acc slope).
  """
  tdist = _upcast(tdist)
  tmid = 0.5 * (tdist[..., 1:] + tdist[..., :-1])
  acc = jnp.sum(weights, -1)
  depth = jnp.sum(weights * tmid, -1) / jnp.maximum(acc, acc_floor)
  return jnp.clip(depth, tdist[..., 0], tdist[..., -1])


def composite_background(rgb, acc, background):
  """rgb [..., 3] premultiplied foreground + (1 - acc) * background [..., 3] or [3]."""
  return rgb + (1. - acc[..., None]) * background


def expected_normal(weights, normals):
  """Unit-length rendered normal (zero for empty rays). [..., N], [..., N, 3] -> [..., 3]."""
  return nmath.safe_normalize(expected(weights, normals))
