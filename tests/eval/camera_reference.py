"""Brute-force reference for pinhole rays, shared by the eval, relight and nerfcast tests.

Independent of eval.cameras' unprojection: it checks rays by the forward direction.
Each pixel's ray, one pixel at a time, must project (world -> OpenCV camera via the
inverted pose, then K) back onto that pixel's centre, in front of the camera.
"""
import numpy as np


def random_cameras(rng, n, height, width):
  """n random OpenGL camera-to-world poses [n, 4, 4] and off-centre intrinsics [n, 3, 3]."""
  c2w = np.tile(np.eye(4), (n, 1, 1))
  for m in c2w:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
      q[:, 0] *= -1
    m[:3, :3], m[:3, 3] = q, rng.normal(size=3) * 2
  k = np.zeros((n, 3, 3))
  k[:, 0, 0] = rng.uniform(0.8, 1.5, n) * width
  k[:, 1, 1] = rng.uniform(0.8, 1.5, n) * height
  k[:, 0, 2] = rng.uniform(0.3, 0.7, n) * width
  k[:, 1, 2] = rng.uniform(0.3, 0.7, n) * height
  k[:, 2, 2] = 1.0
  return c2w, k


def project(c2w, k, point):
  """World point [3] -> (pixel (u, v), depth) seen by one OpenGL camera, via OpenCV axes."""
  w2c_cv = np.linalg.inv(c2w @ np.diag([1.0, -1.0, -1.0, 1.0]))  # OpenCV: y down, looks down +z
  p = w2c_cv @ np.append(point, 1.0)
  uvw = k @ p[:3]
  return uvw[:2] / uvw[2], p[2]


def check_rays(origins, directions, c2w, k, centres_uv, atol_px=1e-3):
  """origins, directions [n, h, w, 3] of rays meant to pass through the image points
  centres_uv [h, w, 2] (pixels): each ray, one by one, projects onto its point."""
  n, h, w, _ = directions.shape
  for view in range(n):
    for row in range(h):
      for col in range(w):
        o, d = np.asarray(origins[view, row, col], np.float64), np.asarray(directions[view, row, col], np.float64)
        np.testing.assert_allclose(np.linalg.norm(d), 1.0, atol=1e-5)
        np.testing.assert_allclose(o, c2w[view, :3, 3], atol=1e-5)
        uv, depth = project(c2w[view], k[view], o + 2.5 * d)
        assert depth > 0, (view, row, col)
        np.testing.assert_allclose(uv, centres_uv[row, col], atol=atol_px, err_msg=f"ray {(view, row, col)}")


def pixel_centres(height, width, image_hw=None):
  """[h, w, 2] (u, v) of the centres of an h x w grid laid over an image of image_hw pixels
  (default: the grid is the image: pixel (i, j)'s centre is (i + 0.5, j + 0.5))."""
  big_h, big_w = image_hw or (height, width)
  uv = np.zeros((height, width, 2))
  for row in range(height):
    for col in range(width):
      uv[row, col] = ((col + 0.5) * big_w / width, (row + 0.5) * big_h / height)
  return uv
