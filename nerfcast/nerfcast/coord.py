"""Coordinates: scene contraction, the bounded object box, ray spacing and
Zip-NeRF-style multisamples of conical frustums.

Choices where the papers leave room (all knobs on NerfCastConfig):
* Contraction is mip-NeRF 360's  x -> (2 - 1/|x|) x/|x|  for |x| > 1; an
  isotropic std is mapped by det(J)^(1/3) of that map (Zip-NeRF), computed in
  closed form: det J = (1/r^2) ((2 - 1/r)/r)^2.
* Multisamples: `num_multisamples` points per interval, spread evenly in t,
  at angles of two interleaved triangles (0, 2, 4, 3, 5, 1) * pi/3 on a circle
  of radius `multisample_radius_scale * r * t`, each an isotropic Gaussian of
  std `multisample_std_scale * r * t` (r = cone radius at unit distance).
  The whole pattern is rotated by a random angle per interval in training.
"""
import jax.numpy as jnp
import numpy as np

from nerfcast import math as nmath

# Grid coordinates are in [0, 1]^3. The contracted ball has radius 2.
CONTRACTED_RADIUS = 2.0


def contract(x):
  """mip-NeRF 360 contraction of points. [..., 3] -> [..., 3] in the ball of radius 2."""
  sq = jnp.maximum(jnp.sum(x**2, -1, keepdims=True), nmath.NORMALIZE_EPS_SQ)
  r = jnp.sqrt(sq)
  scale = jnp.where(r <= 1., 1., (2. - 1. / jnp.maximum(r, 1.)) / jnp.maximum(r, 1.))
  return scale * x


def contract_std_scale(x):
  """det(J_contract(x))^(1/3): how much an isotropic std shrinks. [..., 3] -> [..., 1]."""
  r = jnp.maximum(nmath.safe_norm(x, keepdims=True), 1.)
  det = (1. / r**2) * ((2. - 1. / r) / r)**2
  return jnp.where(r <= 1., 1., det**(1. / 3.))


def contracted_to_grid(x):
  """Ball of radius 2 -> [0, 1]^3. [..., 3] -> [..., 3]."""
  return x / (2. * CONTRACTED_RADIUS) + 0.5


def box_to_grid(x, box_min, box_max):
  """Object box -> [0, 1]^3. [..., 3] -> [..., 3]."""
  box_min = jnp.asarray(box_min, x.dtype)
  box_max = jnp.asarray(box_max, x.dtype)
  return (x - box_min) / (box_max - box_min)


def inside_box(x, box_min, box_max):
  """Whether points are in the (closed) box. [..., 3] -> [...] bool."""
  return jnp.all((x >= jnp.asarray(box_min, x.dtype)) & (x <= jnp.asarray(box_max, x.dtype)), -1)


def intersect_box(origins, directions, box_min, box_max):
  """Slab test. [R, 3] x [R, 3] -> t_enter [R, 1], t_exit [R, 1]; t_exit < t_enter = miss.

  Zero direction components are nudged to +-tiny so 1/d is +-huge, not inf*0.
  """
  box_min = jnp.asarray(box_min, origins.dtype)
  box_max = jnp.asarray(box_max, origins.dtype)
  tiny = 1e-12
  d = jnp.where(jnp.abs(directions) < tiny, jnp.where(directions < 0, -tiny, tiny), directions)
  t0 = (box_min - origins) / d
  t1 = (box_max - origins) / d
  t_enter = jnp.max(jnp.minimum(t0, t1), -1, keepdims=True)
  t_exit = jnp.min(jnp.maximum(t0, t1), -1, keepdims=True)
  return t_enter, t_exit


def spacing_fns(kind):
  """(fn, inverse) mapping metric distance t to a spacing coordinate.

  'linear': t; 'inverse': Zip-NeRF's  t/2 for t < 1, 1 - 1/(2t) beyond (so
  samples are uniform in contracted distance for rays from near the origin).
  """
  if kind == 'linear':
    return (lambda t: t), (lambda s: s)
  if kind == 'inverse':
    def fn(t):
      return jnp.where(t < 1, 0.5 * t, 1. - 0.5 / jnp.maximum(t, 1.))
    def inv(s):
      return jnp.where(s < 0.5, 2. * s, 0.5 / jnp.maximum(1. - s, 1e-6))
    return fn, inv
  raise ValueError(f'unknown ray spacing {kind!r} (expected "linear" or "inverse")')


def s_to_t(sdist, near, far, kind):
  """Normalised spacing sdist in [0, 1] -> metric distance between near and far. [R, N] -> [R, N]."""
  fn, inv = spacing_fns(kind)
  g_near, g_far = fn(near), fn(far)
  return inv(sdist * g_far + (1. - sdist) * g_near)


def multisample(origins, directions, radii, tdist, num_multisamples, radius_scale, std_scale,
                rotation=None):
  """Zip-NeRF-style multisamples of conical frustums.

  Args:
    origins, directions: [..., 3]; radii: [..., 1] cone radius at unit distance.
    tdist: [..., N+1] interval endpoints.
    rotation: None for the fixed (test-time) pattern, else [..., N] angles
      (radians) rotating it per interval (random in training).
  Returns:
    means [..., N, M, 3] and isotropic stds [..., N, M, 1] (world units).
  """
  t0, t1 = tdist[..., :-1], tdist[..., 1:]
  m = num_multisamples
  if m == 1:
    frac = jnp.full((1,), 0.5, tdist.dtype)
    angles = jnp.zeros((1,), tdist.dtype)
  else:
    frac = (jnp.arange(m, dtype=tdist.dtype) + 0.5) / m
    pattern = np.array([0, 2, 4, 3, 5, 1] * ((m + 5) // 6))[:m]
    angles = jnp.asarray(pattern * np.pi / 3, tdist.dtype)
  if rotation is not None:
    angles = angles + rotation[..., None]
  t = t0[..., None] + (t1 - t0)[..., None] * frac  # [..., N, M]
  u, v = nmath.orthonormal_basis(directions)
  r = radii[..., None, :] * t  # [..., N, M] cone radius at t
  offset_r = jnp.zeros_like(r) if m == 1 else radius_scale * r
  lateral = (jnp.cos(angles)[..., None] * u[..., None, None, :] +
             jnp.sin(angles)[..., None] * v[..., None, None, :])
  means = (origins[..., None, None, :] + t[..., None] * directions[..., None, None, :] +
           offset_r[..., None] * lateral)
  stds = (std_scale * r)[..., None]
  return means, stds
