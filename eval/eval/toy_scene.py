"""A tiny analytic scene writer for tests and smoke runs (no renderer needed).

A sphere of radius 0.5 at the origin, shaded in numpy (Lambert + Blinn-Phong under
one directional light per illumination, plus ambient), seen by cameras on a
sphere looking at the origin. Training frame k is lit by illumination k mod
`num_lights`; test frames by the reference's illumination (frame 0's), as the
paper's evaluation scenes are.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import cameras, imageio
from eval.scene import Bounds, Frame, Intrinsics, Scene, save_scene, set_default_reference


def _light(k: int) -> tuple[np.ndarray, np.ndarray]:
  rng = np.random.default_rng(1000 + k)
  direction = rng.normal(size=3)
  direction[2] = abs(direction[2]) + 0.3
  colour = 0.6 + 0.8 * rng.random(3)
  return direction / np.linalg.norm(direction), colour


def shade_sphere(c2w: np.ndarray, intr: Intrinsics, light: int, shininess: float = 40.0):
  """Linear RGB [H, W, 3] and mask [H, W] of the toy sphere seen from c2w."""
  rays = cameras.pixel_rays(intr.matrix()[None], c2w[None], intr.height, intr.width)
  o, d = rays["origins"][0].astype(np.float64), rays["directions"][0].astype(np.float64)
  b = np.sum(o * d, -1)
  disc = b * b - (np.sum(o * o, -1) - 0.25)
  hit = disc > 0
  t = -b - np.sqrt(np.maximum(disc, 0.0))
  x = o + t[..., None] * d
  n = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
  albedo = 0.5 + 0.4 * np.stack([np.sin(6 * n[..., 0]), np.cos(5 * n[..., 1]), np.sin(4 * n[..., 2])], -1) ** 2 * 0.5
  ldir, lcol = _light(light)
  diffuse = np.clip(np.sum(n * ldir, -1), 0, None)[..., None] * albedo * lcol
  h = ldir - d
  h /= np.linalg.norm(h, axis=-1, keepdims=True)
  spec = np.clip(np.sum(n * h, -1), 0, None)[..., None] ** shininess * lcol * 0.5
  rgb = np.where(hit[..., None], diffuse + spec + 0.05 * albedo, 0.0)
  return rgb.astype(np.float32), hit.astype(np.float32)


def write_toy_scene(root, *, num_train: int = 6, num_test: int = 3, size: int = 32,
                    num_lights: int | None = None, linear: bool = False, seed: int = 0) -> Scene:
  """Writes the toy scene to `root` (PNG + separate masks, or EXR when linear)."""
  root = Path(root)
  rng = np.random.default_rng(seed)
  num_lights = num_train if num_lights is None else num_lights
  focal = size * 1.2
  intr = Intrinsics(focal, focal, size / 2, size / 2, size, size)
  frames = []
  for split, count in (("train", num_train), ("test", num_test)):
    for k in range(count):
      v = rng.normal(size=3)
      v[2] = abs(v[2]) * 0.8 + 0.1
      c2w = cameras.look_at(2.5 * v / np.linalg.norm(v), np.zeros(3))
      light = k % num_lights if split == "train" else 0
      rgb, mask = shade_sphere(c2w, intr, light)
      name = f"{split}_{k:03d}"
      ext = ".exr" if linear else ".png"
      imageio.write_image(root / "images" / f"{name}{ext}", rgb, color_space="linear")
      imageio.write_png(root / "masks" / f"{name}.png", mask[..., None])
      frames.append(Frame(name=name, image=f"images/{name}{ext}", mask=f"masks/{name}.png",
                          color_space="linear" if linear else "srgb", intrinsics=intr,
                          camera_to_world=c2w, split=split, illumination=f"light_{light:02d}"))
  set_default_reference(frames)
  scene = Scene(root=root, name="toy_sphere", frames=frames, bounds=Bounds("sphere", (0, 0, 0), 0.6),
                material_class="standard", provenance={"generator": "eval.toy_scene", "seed": seed},
                illuminations={f"light_{k:02d}": {"map": None} for k in range(num_lights)})
  save_scene(scene)
  return scene
