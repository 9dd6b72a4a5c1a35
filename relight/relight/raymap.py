"""Raymaps relative to the reference camera, and camera-pose tokens.

Cameras are camera-to-world matrices c2w [N, 4, 4] in the OpenGL convention
(camera x right, y up, looking down -z) and pinhole intrinsics [N, 3, 3] in
image pixels (K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], image row v grows
downwards, pixel (u, v) = (0, 0) is the top-left corner of the top-left
pixel). A raymap holds per latent pixel the ray origin and unit direction,
both expressed in the reference camera's frame, so the reference camera sits
at the origin looking down -z and the model never sees world coordinates.
"""
import jax.numpy as jnp

from eval import cameras


def relative_poses(c2w, ref_index=0):
  """c2w [N, 4, 4] -> poses in the reference camera's frame, [N, 4, 4]."""
  return jnp.linalg.inv(c2w[ref_index])[None] @ c2w


def camera_rays(c2w, intrinsics, latent_hw, image_hw):
  """Ray origins and unit directions at latent-pixel centres (eval.cameras.pinhole_rays).

  Args:
    c2w: [N, 4, 4] camera-to-world (OpenGL convention).
    intrinsics: [N, 3, 3] in pixels of the image of size image_hw.
    latent_hw: (h, w) of the latent grid (each latent pixel covers
      image_hw / latent_hw image pixels).
    image_hw: (H, W) of the images the intrinsics refer to.
  Returns:
    origins [N, h, w, 3], directions [N, h, w, 3] (unit length).
  """
  h, w = latent_hw
  big_h, big_w = image_hw
  u = (jnp.arange(w) + 0.5) * (big_w / w)
  v = (jnp.arange(h) + 0.5) * (big_h / h)
  uu, vv = jnp.meshgrid(u, v)  # [h, w]
  return cameras.pinhole_rays(intrinsics, c2w, uu, vv, xp=jnp)


def raymaps(c2w, intrinsics, latent_hw, image_hw, ref_index=0):
  """Raymaps [N, h, w, 6] = (origin, direction) in the reference camera frame."""
  origins, directions = camera_rays(relative_poses(c2w, ref_index), intrinsics, latent_hw,
                                    image_hw)
  return jnp.concatenate([origins, directions], axis=-1)


def reference_map(num_views, latent_hw, ref_index=0):
  """One-channel map [N, h, w, 1]: ones for the reference view, zeros otherwise."""
  onehot = (jnp.arange(num_views) == ref_index).astype(jnp.float32)
  return jnp.broadcast_to(onehot[:, None, None, None], (num_views, *latent_hw, 1))


def reference_views(ref_map):
  """Which views are the reference, [B, N] bool, from a reference map [B, N, h, w, 1]
  (reference_map's inverse; the one reading of the map, for the UNet and the loss)."""
  b, n = ref_map.shape[:2]
  return ref_map.reshape(b, n, -1).mean(-1) > 0.5


def pose_tokens(raymap, grid=4):
  """Camera-pose tokens: the raymap average-pooled to a grid x grid layout.

  A pooled raymap determines the pose and field of view of its camera (the
  origin and the directions of grid^2 cones), so the UNet can cross-attend to
  camera-pose tokens built from its own raymap input.

  Args:
    raymap: [..., h, w, 6] with h and w divisible by grid.
    grid: tokens per side.
  Returns:
    [..., grid * grid, 6].
  """
  *lead, h, w, c = raymap.shape
  if h % grid or w % grid:
    raise ValueError(f"pose_tokens: latent size {h}x{w} not divisible by grid {grid}")
  r = raymap.reshape(*lead, grid, h // grid, grid, w // grid, c).mean(axis=(-4, -2))
  return r.reshape(*lead, grid * grid, c)
