"""Independent numpy references for the geometry tests (no Mitsuba): pinhole
projection and a supersampled triangle rasteriser, in the OpenGL camera convention."""
import numpy as np


def raster_coverage(vertices, faces, c2w, intr, supersample=4):
  """Independent numpy rasteriser: fraction [H, W] of each pixel covered by the
  mesh's projected triangles (OpenGL camera), from supersample^2 samples per pixel."""
  w2c = np.linalg.inv(np.asarray(c2w, np.float64))
  cam = vertices @ w2c[:3, :3].T + w2c[:3, 3]
  z = -cam[:, 2]
  assert np.all(z > 0), "test geometry must be in front of the camera"
  px = intr.fx * cam[:, 0] / z + intr.cx
  py = intr.cy - intr.fy * cam[:, 1] / z
  h, w = intr.height, intr.width
  s = supersample
  covered = np.zeros((h * s, w * s), bool)
  gx = (np.arange(w * s) + 0.5) / s
  gy = (np.arange(h * s) + 0.5) / s
  for tri in faces:
    x, y = px[tri], py[tri]
    c0, c1 = int(max(0, np.floor(x.min() * s))), int(min(w * s, np.ceil(x.max() * s) + 1))
    r0, r1 = int(max(0, np.floor(y.min() * s))), int(min(h * s, np.ceil(y.max() * s) + 1))
    if c0 >= c1 or r0 >= r1:
      continue
    sx, sy = np.meshgrid(gx[c0:c1], gy[r0:r1])
    d = (y[1] - y[2]) * (x[0] - x[2]) + (x[2] - x[1]) * (y[0] - y[2])
    if abs(d) < 1e-12:
      continue
    l0 = ((y[1] - y[2]) * (sx - x[2]) + (x[2] - x[1]) * (sy - y[2])) / d
    l1 = ((y[2] - y[0]) * (sx - x[2]) + (x[0] - x[2]) * (sy - y[2])) / d
    inside = (l0 >= 0) & (l1 >= 0) & (l0 + l1 <= 1)
    covered[r0:r1, c0:c1] |= inside
  return covered.reshape(h, s, w, s).mean(axis=(1, 3))


def project(points, c2w, intr):
  """Pixel coordinates [N, 2] (x right, y down) of world points."""
  w2c = np.linalg.inv(np.asarray(c2w, np.float64))
  cam = points @ w2c[:3, :3].T + w2c[:3, 3]
  z = -cam[:, 2]
  return np.stack([intr.fx * cam[:, 0] / z + intr.cx, intr.cy - intr.fy * cam[:, 1] / z], 1)
