"""Camera poses for datagen and the OpenGL <-> Mitsuba camera conversion.

Our poses are OpenGL camera-to-world matrices (eval.cameras: x right, y up,
looks down -z). Mitsuba's perspective sensor looks down its local +z with +y
up, so its x points left. The two frames differ by a rotation of 180 degrees
about the camera's y axis (flip x and z):

    to_world_mitsuba = c2w_opengl @ diag(-1, 1, -1, 1)

diag(-1, 1, -1, 1) is its own inverse, so the same product converts back.
Pixel centres are at (i + 0.5, j + 0.5) in both; fx = fy = W / (2 tan(fov_x / 2)).
"""
from __future__ import annotations

import numpy as np

from eval import cameras as eval_cameras
from eval.errors import InputError
from eval.scene import Intrinsics

MITSUBA_FROM_OPENGL = np.diag([-1.0, 1.0, -1.0, 1.0])


def opengl_to_mitsuba(c2w) -> np.ndarray:
  """[..., 4, 4] OpenGL camera-to-world -> Mitsuba sensor to_world."""
  return np.asarray(c2w, np.float64) @ MITSUBA_FROM_OPENGL


def mitsuba_to_opengl(to_world) -> np.ndarray:
  """[..., 4, 4] Mitsuba sensor to_world -> OpenGL camera-to-world."""
  return np.asarray(to_world, np.float64) @ MITSUBA_FROM_OPENGL


def fov_to_fill(distance: float, radius: float = 1.0, fill: float = 0.9) -> float:
  """Horizontal fov (degrees) in which a sphere of `radius` at `distance` spans `fill` of the width."""
  if distance <= radius:
    raise ValueError(f"camera distance {distance} must exceed the object radius {radius}")
  half_angle = np.arcsin(radius / distance)  # angular radius of the bounding sphere
  return float(np.degrees(2.0 * np.arctan(np.tan(half_angle) / fill)))


def intrinsics_for(fov_x_deg: float, width: int, height: int | None = None) -> Intrinsics:
  height = width if height is None else height
  return Intrinsics.from_fov(np.radians(fov_x_deg), width, height)


def sample_positions(rng, n: int, distance: float, hemisphere: bool = True, min_elevation_deg: float = 5.0) -> np.ndarray:
  """[n, 3] camera centres on a sphere of `distance`, uniform in area.

  hemisphere: only above the horizon (z >= sin(min_elevation)), as for an
  object resting on the ground.
  """
  lo = np.sin(np.radians(min_elevation_deg)) if hemisphere else -0.95
  z = rng.uniform(lo, 0.95, n)
  phi = rng.uniform(0.0, 2 * np.pi, n)
  r = np.sqrt(1 - z * z)
  return distance * np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def sample_poses(rng, n: int, distance: float, hemisphere: bool = True, target=(0.0, 0.0, 0.0)) -> np.ndarray:
  """[n, 4, 4] OpenGL camera-to-world looking at `target`, world up +Z."""
  positions = sample_positions(rng, n, distance, hemisphere)
  if n == 0:
    return np.zeros((0, 4, 4))
  return np.stack([eval_cameras.look_at(p, target, (0.0, 0.0, 1.0)) for p in positions])


def check_outside(c2w, radius: float = 1.0, where="<camera>") -> None:
  """Rejects a camera whose centre lies inside the object's bounding sphere.

  Every asset is normalised into the unit sphere, so a camera closer than
  `radius` to the origin may sit inside the object (and always sees it cut).
  """
  c2w = eval_cameras.validate_pose(c2w, where)
  d = float(np.linalg.norm(c2w[:3, 3]))
  if d <= radius:
    raise InputError(where, f"camera centre is inside the object (distance {d:.3g} from its centre, object radius {radius:.3g})")
