"""Math helpers with well-defined values AND gradients everywhere.

Every `safe_*` function clamps its input to a range where the plain function
and its derivative are finite, and defines the derivative from the clamped
value (custom_jvp), so that e.g. `safe_sqrt(0)` has a large-but-finite slope
instead of inf, and `safe_normalize(0)` returns 0 with a bounded Jacobian.
This is what the rest of nerfcast uses instead of `nan_to_num`.
"""
import jax
import jax.numpy as jnp
import numpy as np

# Floor of the squared norm in `safe_normalize` (norm floor 1e-7). Vectors
# shorter than that (e.g. density gradients in empty space) normalise to 0.
NORMALIZE_EPS_SQ = 1e-14


def _tiny(dtype):
  return np.asarray(jnp.finfo(dtype).tiny, dtype)


def _float(x):
  x = jnp.asarray(x)
  return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _max_exp_arg(dtype):
  # log of the largest finite value, minus a margin so exp(x) * small stays finite.
  return np.asarray(np.log(float(jnp.finfo(dtype).max)) - 1.0, dtype)


@jax.custom_jvp
def safe_exp(x):
  """exp(x) with the argument clamped below log(max): never inf. [...] -> [...]."""
  return jnp.exp(jnp.minimum(x, _max_exp_arg(x.dtype)))


@safe_exp.defjvp
def _safe_exp_jvp(primals, tangents):
  (x,), (x_dot,) = primals, tangents
  y = safe_exp(x)
  # Slope of the clamped function is 0 above the clamp, exp(x) below.
  return y, jnp.where(x < _max_exp_arg(x.dtype), y * x_dot, 0.)


def _log_eps(dtype):
  return np.asarray(np.sqrt(float(jnp.finfo(dtype).tiny)), dtype)


@jax.custom_jvp
def safe_log(x):
  """log(max(x, sqrt(tiny))): finite for x <= 0, slope bounded by 1/sqrt(tiny)."""
  return jnp.log(jnp.maximum(x, _log_eps(x.dtype)))


@safe_log.defjvp
def _safe_log_jvp(primals, tangents):
  (x,), (x_dot,) = primals, tangents
  eps = _log_eps(x.dtype)
  y = safe_log(x)
  return y, jnp.where(x > eps, x_dot / jnp.maximum(x, eps), 0.)


@jax.custom_jvp
def safe_sqrt(x):
  """sqrt(max(x, 0)) with slope 0.5 / max(sqrt(x), machine eps); 0 for x <= 0."""
  return jnp.sqrt(jnp.maximum(x, 0.))


@safe_sqrt.defjvp
def _safe_sqrt_jvp(primals, tangents):
  (x,), (x_dot,) = primals, tangents
  y = safe_sqrt(x)
  eps = np.asarray(jnp.finfo(x.dtype).eps, x.dtype)
  return y, jnp.where(x > 0, 0.5 * x_dot / jnp.maximum(y, eps), 0.)


def safe_div(n, d, eps=None):
  """n / d, and 0 where |d| < eps (default: tiny). Double-where: no NaN grads."""
  n, d = _float(n), _float(d)
  eps = _tiny(d.dtype) if eps is None else eps
  small = jnp.abs(d) < eps
  d_safe = jnp.where(small, jnp.ones_like(d), d)
  return jnp.where(small, jnp.zeros_like(n * d), n / d_safe)


def safe_arccos(x):
  """arccos with its argument clipped to [-1+eps, 1-eps] (finite slope)."""
  x = _float(x)
  eps = np.asarray(jnp.finfo(x.dtype).eps, x.dtype)
  return jnp.arccos(jnp.clip(x, -1. + eps, 1. - eps))


def safe_normalize(x, eps_sq=NORMALIZE_EPS_SQ):
  """x / |x| along the last axis; vectors with |x|^2 < eps_sq map to ~0.

  Computed in at least float32 (a bf16 norm floor would be far too coarse).
  [..., C] -> [..., C] in x's dtype.
  """
  x = _float(x)
  xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
  sq = jnp.sum(xf**2, axis=-1, keepdims=True)
  # max() has zero slope below the floor, so the Jacobian there is I / sqrt(eps).
  return (xf / jnp.sqrt(jnp.maximum(sq, eps_sq))).astype(x.dtype)


def safe_norm(x, eps_sq=NORMALIZE_EPS_SQ, keepdims=False):
  """|x| along the last axis with a finite slope at 0 (floored at sqrt(eps_sq))."""
  x = _float(x)
  return jnp.sqrt(jnp.maximum(jnp.sum(x**2, axis=-1, keepdims=keepdims), eps_sq))


def dot(a, b, keepdims=True):
  """Inner product along the last axis. [..., C] x [..., C] -> [..., 1]."""
  return jnp.sum(a * b, axis=-1, keepdims=keepdims)


def orthonormal_basis(d):
  """Two unit vectors u, v with (u, v, d) orthonormal. [..., 3] -> 2 x [..., 3].

  Picks the helper axis least aligned with d, so it never degenerates.
  """
  d = safe_normalize(d)
  use_x = jnp.abs(d[..., :1]) < 0.6
  helper = jnp.where(use_x, jnp.array([1., 0., 0.], d.dtype),
                     jnp.array([0., 1., 0.], d.dtype))
  u = safe_normalize(jnp.cross(d, helper))
  v = jnp.cross(d, u)
  return u, v


def pos_enc(x, min_deg, max_deg, append_identity=True):
  """Sinusoidal encoding of x at frequencies 2^[min_deg, max_deg). [..., C] -> [..., C']."""
  scales = 2.**jnp.arange(min_deg, max_deg, dtype=x.dtype)
  xb = (x[..., None, :] * scales[:, None]).reshape(x.shape[:-1] + (-1,))
  four = jnp.sin(jnp.concatenate([xb, xb + 0.5 * jnp.pi], axis=-1))
  return jnp.concatenate([x, four], axis=-1) if append_identity else four
