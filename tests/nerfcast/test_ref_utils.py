"""Reflection utilities against analytic formulas."""
import jax
import jax.numpy as jnp
import numpy as np

from nerfcast import ref_utils


def _unit(x):
  return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_reflect_matches_householder_and_preserves_angle():
  rng = np.random.default_rng(0)
  d = _unit(rng.normal(size=(100, 3)))
  n = _unit(rng.normal(size=(100, 3)))
  r = np.asarray(ref_utils.reflect(jnp.asarray(d), jnp.asarray(n)))
  householder = np.eye(3)[None] - 2 * n[:, :, None] * n[:, None, :]
  np.testing.assert_allclose(r, np.einsum('bij,bj->bi', householder, d), atol=1e-6)
  np.testing.assert_allclose(np.linalg.norm(r, axis=-1), 1., rtol=1e-6)
  # Same angle to the normal (on the other side), coplanar with d and n.
  np.testing.assert_allclose(np.sum(r * n, -1), -np.sum(d * n, -1), atol=1e-6)
  np.testing.assert_allclose(np.linalg.det(np.stack([d, n, r], 1)), 0., atol=1e-5)
  # Mirror at normal incidence sends the ray straight back.
  np.testing.assert_allclose(ref_utils.reflect(jnp.array([0., 0., -1.]), jnp.array([0., 0., 1.])),
                             [0., 0., 1.])


def test_grazing_reflection_is_identity_with_finite_grads():
  d = jnp.array([1., 0., 0.])
  n = jnp.array([0., 0., 1.])  # d is tangent to the surface
  np.testing.assert_allclose(ref_utils.reflect(d, n), d, atol=1e-7)
  jac = jax.jacfwd(ref_utils.reflect, argnums=(0, 1))(d, n)
  assert all(bool(jnp.all(jnp.isfinite(j))) for j in jac)


def test_cone_directions_centre_plus_circle():
  rng = np.random.default_rng(1)
  center = _unit(rng.normal(size=(4, 3)))
  radius = np.array([[0.1], [0.3], [0.], [1.]])
  dirs = np.asarray(ref_utils.cone_directions(jnp.asarray(center), jnp.asarray(radius), 5))
  assert dirs.shape == (4, 5, 3)
  np.testing.assert_allclose(dirs[:, 0], center, atol=1e-6)
  np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1., rtol=1e-6)
  # Each ring direction is normalize(c + r e), e unit and orthogonal to c: angle atan(r).
  cosines = np.sum(dirs[:, 1:] * center[:, None], -1)
  np.testing.assert_allclose(cosines, np.cos(np.arctan(radius)) * np.ones((1, 4)), atol=1e-6)
  # Four ring rays equally spaced: opposite ones are symmetric about the centre.
  for i in (0, 1, 3):
    mid = _unit(dirs[i, 1] + dirs[i, 3])
    np.testing.assert_allclose(mid, center[i], atol=1e-5)
  # A rotation offset moves the ring but keeps its angle.
  rot = np.asarray(ref_utils.cone_directions(jnp.asarray(center), jnp.asarray(radius), 5,
                                             jnp.full((4, 1), 0.7)))
  np.testing.assert_allclose(np.sum(rot[:, 1:] * center[:, None], -1), cosines, atol=1e-6)
  assert np.max(np.abs(rot[0, 1:] - dirs[0, 1:])) > 1e-2


def test_normal_losses_asymmetric_stop_gradients():
  w = jnp.array([[0.5, 0.25]])
  n_dens = jnp.array([[[0., 0., 1.], [1., 0., 0.]]])
  n_pred = jnp.array([[[0., 1., 0.], [1., 0., 0.]]])
  a, b = 2., 0.1
  loss = ref_utils.predicted_normal_loss(w, n_dens, n_pred, a, b)
  np.testing.assert_allclose(loss, [0.5 * (a + b) * 1. + 0.25 * 0.], rtol=1e-6)
  gw, gd, gp = jax.grad(lambda w, d, p: jnp.sum(ref_utils.predicted_normal_loss(w, d, p, a, b)),
                        argnums=(0, 1, 2))(w, n_dens, n_pred)
  np.testing.assert_allclose(gw, 0.)  # weights are stopped
  np.testing.assert_allclose(gp, -a * w[..., None] * n_dens, rtol=1e-6)
  np.testing.assert_allclose(gd, -b * w[..., None] * n_pred, rtol=1e-6)


def test_orientation_loss_analytic():
  w = jnp.array([[0.5, 0.5]])
  dirs = jnp.array([[0., 0., -1.]])
  normals = jnp.array([[[0., 0., 1.], [0., 0.6, -0.8]]])  # facing the camera, then away
  np.testing.assert_allclose(ref_utils.orientation_loss(w, normals, dirs), [0.5 * 0.8**2],
                             rtol=1e-6)
