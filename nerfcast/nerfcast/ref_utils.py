"""Reflection utilities (Ref-NeRF / NeRF-Casting).

Conventions: `d` is the unit viewing direction (camera -> scene), `n` a unit
normal. The reflected direction is d' = d - 2 (n . d) n.
"""
import jax
import jax.numpy as jnp
import numpy as np

from nerfcast import math as nmath


def reflect(d, n):
  """Mirror d about the plane with normal n. [..., 3] x [..., 3] -> [..., 3]."""
  return d - 2. * nmath.dot(n, d) * n


def orientation_loss(weights, normals, dirs):
  """Ref-NeRF: penalise normals facing away from the camera. -> [...].

  weights [..., N], normals [..., N, 3], dirs [..., 3] (camera -> scene).
  """
  n_dot_d = jnp.sum(normals * dirs[..., None, :], -1)
  return jnp.sum(weights * jnp.maximum(0., n_dot_d)**2, -1)


def predicted_normal_loss(weights, normals_density, normals_pred, pred_weight, density_weight):
  """Tie predicted (or per-image shading) normals to density normals, asymmetrically.

  pred_weight * sum w (1 - n_pred . sg(n_dens))   pulls the predicted normals
  density_weight * sum w (1 - sg(n_pred) . n_dens) pulls the density normals
  The ray weights are stopped in both terms (the tie must not move geometry by
  re-weighting samples). Returns [...].
  """
  w = jax.lax.stop_gradient(weights)
  to_pred = 1. - jnp.sum(normals_pred * jax.lax.stop_gradient(normals_density), -1)
  to_dens = 1. - jnp.sum(jax.lax.stop_gradient(normals_pred) * normals_density, -1)
  return jnp.sum(w * (pred_weight * to_pred + density_weight * to_dens), -1)


def cone_directions(center, lobe_radius, num_rays, angle_offset=None):
  """Directions of a secondary cone: the centre plus num_rays-1 on a circle.

  center [..., 3] unit; lobe_radius [..., 1] (tangent-plane radius, ~ the
  angular lobe width 1/kappa); angle_offset [..., 1] rotates the circle (random
  in training), None = 0 (fixed at test). Returns [..., num_rays, 3] unit.
  """
  if num_rays == 1:
    return center[..., None, :]
  u, v = nmath.orthonormal_basis(center)
  k = num_rays - 1
  phi = jnp.arange(k, dtype=center.dtype) * (2. * np.pi / k)
  if angle_offset is not None:
    phi = phi + angle_offset
  ring = (jnp.cos(phi)[..., None] * u[..., None, :] + jnp.sin(phi)[..., None] * v[..., None, :])
  ring = nmath.safe_normalize(center[..., None, :] + lobe_radius[..., None, :] * ring)
  return jnp.concatenate([center[..., None, :], ring], axis=-2)
