"""Camera conventions against independent constructions."""
import numpy as np
import pytest

import camera_reference
from eval import cameras


def _random_rotation(rng):
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  if np.linalg.det(q) < 0:
    q[:, 0] *= -1
  return q


def test_quaternion_roundtrip_and_known_values():
  rng = np.random.default_rng(0)
  for _ in range(20):
    r = _random_rotation(rng)
    q = cameras.rotation_to_quaternion(r)
    np.testing.assert_allclose(cameras.quaternion_to_rotation(q), r, atol=1e-10)
  # 90 degrees about z: (cos 45, 0, 0, sin 45) maps x to y.
  rz = cameras.quaternion_to_rotation([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
  np.testing.assert_allclose(rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_opencv_projection_matches_opengl_rays():
  """A world point projected with an OpenCV w2c (COLMAP style) lies on our OpenGL ray."""
  rng = np.random.default_rng(1)
  r = _random_rotation(rng)
  t = rng.normal(size=3)
  q = cameras.rotation_to_quaternion(r)
  c2w = cameras.world_to_camera_cv_to_c2w(q, t)
  k = cameras.intrinsics_matrix(50.0, 52.0, 16.3, 15.7)
  # A point in front of the OpenCV camera (z > 0).
  p_cam = np.array([0.3, -0.2, 4.0])
  p_world = r.T @ (p_cam - t)
  uv = k @ p_cam
  u, v = uv[:2] / uv[2]
  # Our ray through pixel centre (i + .5, j + .5) = (u, v) => i = u - .5.
  i, j = u - 0.5, v - 0.5
  cam = np.array([(i + 0.5 - k[0, 2]) / k[0, 0], -(j + 0.5 - k[1, 2]) / k[1, 1], -1.0])
  d = c2w[:3, :3] @ cam
  d /= np.linalg.norm(d)
  to_point = p_world - c2w[:3, 3]
  np.testing.assert_allclose(d, to_point / np.linalg.norm(to_point), atol=1e-9)
  q2, t2 = cameras.c2w_to_world_to_camera_cv(c2w)
  np.testing.assert_allclose(cameras.quaternion_to_rotation(q2), r, atol=1e-9)
  np.testing.assert_allclose(t2, t, atol=1e-9)


def test_fov_focal_roundtrip():
  f = cameras.focal_from_camera_angle_x(0.6911112070083618, 800)
  assert abs(f - 1111.1110311937682) < 1e-6  # the lego scene's well-known focal
  assert abs(cameras.camera_angle_x_from_focal(f, 800) - 0.6911112070083618) < 1e-12


def test_pixel_rays_centre_and_radii():
  k = cameras.intrinsics_matrix(10.0, 10.0, 2.0, 2.0)[None]
  c2w = cameras.look_at([0, -3, 0], [0, 0, 0])[None]
  rays = cameras.pixel_rays(k, c2w, 4, 4)
  d = rays["directions"][0]
  np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-6)
  # The principal point lies between the 4 centre pixels; their mean is the view axis.
  centre = d[1:3, 1:3].reshape(-1, 3).mean(0)
  np.testing.assert_allclose(centre / np.linalg.norm(centre), [0, 1, 0], atol=1e-6)
  # Top-left pixel points up (+z) and left (-x) for a camera looking along +y with z up.
  assert d[0, 0, 2] > 0 and d[0, 0, 0] < 0
  np.testing.assert_allclose(rays["radii"][0, 1, 1, 0], (1 / 10) * 2 / np.sqrt(12), rtol=0.02)


def test_pixel_rays_project_back_onto_their_pixel_centres():
  """Brute force, pixel by pixel: each ray, projected with the inverted pose and K, lands
  on its pixel's centre in front of the camera (random poses, off-centre K, H != W)."""
  c2w, k = camera_reference.random_cameras(np.random.default_rng(2), 3, 5, 7)
  rays = cameras.pixel_rays(k, c2w, 5, 7)
  assert rays["directions"].shape == (3, 5, 7, 3) and rays["radii"].shape == (3, 5, 7, 1)
  camera_reference.check_rays(rays["origins"], rays["directions"], c2w, k, camera_reference.pixel_centres(5, 7))
  # Also in jax (relight's raymaps trace it in jit): the same rays.
  import jax.numpy as jnp
  u, v = np.meshgrid(np.arange(7) + 0.5, np.arange(5) + 0.5)
  o, d = cameras.pinhole_rays(jnp.asarray(k, jnp.float32), jnp.asarray(c2w, jnp.float32),
                              jnp.asarray(u, jnp.float32), jnp.asarray(v, jnp.float32), xp=jnp)
  np.testing.assert_allclose(np.asarray(d), rays["directions"], atol=1e-5)
  np.testing.assert_allclose(np.asarray(o), rays["origins"], atol=1e-5)


@pytest.mark.parametrize("bad, needle", [
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "reflection"),
    (np.eye(3), "4x4"),
])
def test_pose_problems(bad, needle):
  assert needle in cameras.pose_problem(bad)
  assert cameras.pose_problem(cameras.look_at([1, 2, 3], [0, 0, 0])) is None


def test_project_points_inverts_pixel_rays():
  """Points along each pixel's ray project back onto that pixel's centre, at the right depth."""
  rng = np.random.default_rng(3)
  h, w = 5, 7
  k = cameras.intrinsics_matrix(6.0, 5.0, 3.2, 2.4)
  c2w = cameras.look_at(np.array([1.5, -2.0, 1.0]), np.zeros(3))
  rays = cameras.pixel_rays(k[None], c2w[None], h, w)
  t = rng.uniform(0.5, 4.0, size=(h, w, 1))
  points = (rays["origins"][0] + t * rays["directions"][0]).reshape(-1, 3)
  xy, depth = cameras.project_points(k, c2w, points)
  jj, ii = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
  np.testing.assert_allclose(xy[:, 0], ii.reshape(-1), atol=1e-4)
  np.testing.assert_allclose(xy[:, 1], jj.reshape(-1), atol=1e-4)
  forward = -c2w[:3, 2]  # OpenGL: the camera looks down -z
  np.testing.assert_allclose(depth, (points - c2w[:3, 3]) @ forward, rtol=1e-5)
  behind = cameras.project_points(k, c2w, (c2w[:3, 3] - forward)[None])[1]
  assert behind[0] < 0
