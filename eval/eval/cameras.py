"""Camera conventions and converters.

Our convention (the scene format's): `camera_to_world` is a 4x4 matrix mapping
camera coordinates to world coordinates, with the OpenGL / Blender / NeRF-synthetic
camera axes: +x right, +y up, the camera looks down -z. Pixel (i, j) (column i, row
j, row 0 at the top) has its centre at (i + 0.5, j + 0.5).

Other conventions and how they map to ours:
* OpenCV / COLMAP: +x right, +y down, looks down +z. c2w_gl = c2w_cv @ diag(1,-1,-1,1)
  (an involution, so the same product converts back). COLMAP stores world-to-camera
  rotation as a unit quaternion (w, x, y, z) and translation t: x_cam = R x_world + t.
* NeRF-synthetic `transforms_*.json`: already OpenGL c2w; intrinsics from
  `camera_angle_x` (horizontal field of view): fx = fy = 0.5 W / tan(0.5 angle).
* Mitsuba: the camera looks down +z with +y up, i.e. x left; see datagen for the flip.
"""
import numpy as np

from eval.errors import InputError

OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
# Tolerance on ||R^T R - I|| (max abs entry) for a rotation to count as orthonormal.
# Poses saved as float32 JSON keep ~1e-7; 1e-4 admits rounding, rejects real skew/scale.
ORTHONORMAL_TOL = 1e-4


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
  """[..., 4, 4] OpenCV camera-to-world -> OpenGL camera-to-world."""
  return np.asarray(c2w, np.float64) @ OPENCV_FROM_OPENGL


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
  """[..., 4, 4] OpenGL camera-to-world -> OpenCV camera-to-world."""
  return np.asarray(c2w, np.float64) @ OPENCV_FROM_OPENGL


def quaternion_to_rotation(q_wxyz) -> np.ndarray:
  """Unit quaternion (w, x, y, z) [..., 4] -> rotation matrix [..., 3, 3]."""
  q = np.asarray(q_wxyz, np.float64)
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  if np.any(~np.isfinite(q)) or np.any(norm < 1e-12):
    raise ValueError(f"quaternion must be finite and non-zero, got {q}")
  w, x, y, z = np.moveaxis(q / norm, -1, 0)
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
      np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
      np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
  ], -2)


def rotation_to_quaternion(rotation) -> np.ndarray:
  """Rotation matrix [3, 3] -> unit quaternion (w, x, y, z) with w >= 0."""
  r = np.asarray(rotation, np.float64)
  # Shepperd's method: pick the largest diagonal combination for stability.
  trace = np.trace(r)
  candidates = np.array([trace, r[0, 0], r[1, 1], r[2, 2]])
  k = int(np.argmax(candidates))
  if k == 0:
    s = np.sqrt(1.0 + trace) * 2
    q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
  elif k == 1:
    s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
    q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
  elif k == 2:
    s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
    q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
  else:
    s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
    q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
  q = np.array(q)
  return q if q[0] >= 0 else -q


def world_to_camera_cv_to_c2w(q_wxyz, t) -> np.ndarray:
  """COLMAP/NAVI-style world-to-camera (OpenCV axes) -> our OpenGL camera-to-world."""
  rotation = quaternion_to_rotation(q_wxyz)
  w2c = np.eye(4)
  w2c[:3, :3] = rotation
  w2c[:3, 3] = np.asarray(t, np.float64)
  return opencv_to_opengl(np.linalg.inv(w2c))


def c2w_to_world_to_camera_cv(c2w) -> tuple[np.ndarray, np.ndarray]:
  """Our OpenGL camera-to-world -> (q_wxyz, t) of an OpenCV world-to-camera."""
  w2c = np.linalg.inv(opengl_to_opencv(c2w))
  return rotation_to_quaternion(w2c[:3, :3]), w2c[:3, 3]


def focal_from_camera_angle_x(camera_angle_x: float, width: int) -> float:
  return 0.5 * width / np.tan(0.5 * camera_angle_x)


def camera_angle_x_from_focal(fx: float, width: int) -> float:
  return 2.0 * np.arctan(0.5 * width / fx)


def intrinsics_matrix(fx, fy, cx, cy) -> np.ndarray:
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """OpenGL camera-to-world [4, 4] at `eye` looking at `target` (up: world up)."""
  eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
  forward = target - eye
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, up)
  if np.linalg.norm(right) < 1e-8:  # looking along `up`: any perpendicular will do
    right = np.cross(forward, np.array([1.0, 0.0, 0.0]) if abs(forward[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
  right /= np.linalg.norm(right)
  cam_up = np.cross(right, forward)
  c2w = np.eye(4)
  c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -forward, eye
  return c2w


def pose_problem(c2w) -> str | None:
  """Why a camera-to-world matrix is invalid, or None if it is valid."""
  c2w = np.asarray(c2w, np.float64)
  if c2w.shape != (4, 4):
    return f"camera_to_world must be 4x4, got shape {c2w.shape}"
  if not np.all(np.isfinite(c2w)):
    return "camera_to_world has NaN or infinite entries"
  if np.max(np.abs(c2w[3] - np.array([0.0, 0.0, 0.0, 1.0]))) > 1e-6:
    return f"camera_to_world bottom row must be [0, 0, 0, 1], got {c2w[3].tolist()}"
  rotation = c2w[:3, :3]
  err = np.max(np.abs(rotation.T @ rotation - np.eye(3)))
  if err > ORTHONORMAL_TOL:
    return f"camera_to_world rotation is not orthonormal (max |R^T R - I| = {err:.3g})"
  if np.linalg.det(rotation) < 0:
    return "camera_to_world rotation is a reflection (det = -1), not a rotation"
  return None


def validate_pose(c2w, where) -> np.ndarray:
  """Returns c2w as float64 [4, 4] or raises InputError naming `where`."""
  problem = pose_problem(c2w)
  if problem:
    raise InputError(where, problem)
  return np.asarray(c2w, np.float64)


def pinhole_rays(intrinsics, camera_to_world, u, v, xp=np):
  """Origins and unit directions of the rays through image points (u, v) of N cameras.

  The one pinhole ray function (nerfcast's pixel rays and relight's raymaps use it).
  Args:
    intrinsics: [N, 3, 3] K matrices (pixels).
    camera_to_world: [N, 4, 4] OpenGL camera-to-world.
    u, v: [H, W] image points in pixels (u right, v down; pixel (i, j)'s centre is
      (i + 0.5, j + 0.5)).
    xp: the array namespace, numpy (float64 on the host) or jax.numpy (traceable in jit).
  Returns:
    origins [N, H, W, 3], directions [N, H, W, 3] (unit length), in xp's arrays.
  """
  fx, fy = intrinsics[:, 0, 0, None, None], intrinsics[:, 1, 1, None, None]
  cx, cy = intrinsics[:, 0, 2, None, None], intrinsics[:, 1, 2, None, None]
  x = (u[None] - cx) / fx
  y = -(v[None] - cy) / fy  # image v down, camera y up
  cam = xp.stack([x, y, -xp.ones_like(x)], axis=-1)  # the camera looks down -z
  world = xp.einsum("nij,nhwj->nhwi", camera_to_world[:, :3, :3], cam)
  directions = world / xp.linalg.norm(world, axis=-1, keepdims=True)
  origins = xp.broadcast_to(camera_to_world[:, None, None, :3, 3], directions.shape)
  return origins, directions


def pixel_rays(intrinsics, camera_to_world, height: int, width: int) -> dict:
  """Rays through pixel centres.

  Args:
    intrinsics: [N, 3, 3] K matrices (pixels).
    camera_to_world: [N, 4, 4] OpenGL camera-to-world.
  Returns:
    dict of float32 arrays: 'origins' [N, H, W, 3], 'directions' [N, H, W, 3]
    (unit length), 'radii' [N, H, W, 1]: the radius at unit distance of the cone
    through the pixel (Zip-NeRF: spacing of neighbouring directions * 2/sqrt(12)).
  """
  k = np.asarray(intrinsics, np.float64)
  c2w = np.asarray(camera_to_world, np.float64)
  # One column past the right edge: the last pixel's spacing to its neighbour.
  u, v = np.meshgrid(np.arange(width + 1, dtype=np.float64) + 0.5,
                     np.arange(height, dtype=np.float64) + 0.5, indexing="xy")
  origins, world = pinhole_rays(k, c2w, u, v)
  spacing = np.linalg.norm(world[:, :, 1:] - world[:, :, :-1], axis=-1, keepdims=True)
  return {
      "origins": origins[:, :, :-1].astype(np.float32),
      "directions": world[:, :, :-1].astype(np.float32),
      "radii": (spacing * 2.0 / np.sqrt(12.0)).astype(np.float32),
  }


def project_points(intrinsics, camera_to_world, points) -> tuple[np.ndarray, np.ndarray]:
  """Pixel coordinates and depth of world points: the inverse of `pixel_rays`.

  intrinsics [3, 3], camera_to_world [4, 4] (OpenGL: the camera looks down -z),
  points [P, 3] -> xy [P, 2] (x right, y down, pixel (i, j)'s centre at
  (i + 0.5, j + 0.5)), depth [P] along the optical axis (> 0 in front).
  """
  c2w = np.asarray(camera_to_world, np.float64)
  cam = (np.asarray(points, np.float64) - c2w[:3, 3]) @ c2w[:3, :3]  # R^T (p - o)
  depth = -cam[:, 2]
  safe = np.where(depth > 1e-9, depth, 1.0)
  k = np.asarray(intrinsics, np.float64)
  x = k[0, 0] * cam[:, 0] / safe + k[0, 2]
  y = -k[1, 1] * cam[:, 1] / safe + k[1, 2]
  return np.stack([x, y], -1), depth
