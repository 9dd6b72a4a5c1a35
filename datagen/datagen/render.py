"""Rendering with Mitsuba 3: scene dicts, AOVs, alpha un-premultiplication.

One `Renderer` per process holds the variant and the integrator (an `aov`
integrator with a nested `path` integrator: the nested one gives RGB and
alpha, the aov one depth and shading normal). Emitters are hidden from camera
rays, so the film's RGB is premultiplied by coverage; we un-premultiply to the
straight-alpha RGB the scene format stores, and take the mask from alpha.

Frames (conventions):
* World: ours, +Z up. Mitsuba's world coordinates are used as is.
* Envmap: Mitsuba's envmap is +Y up in its local frame with u = atan2(x, -z) /
  2 pi; ENVMAP_TO_WORLD = Rz(90) Rx(90) maps it onto our convention
  (datagen.envmaps: Blender's equirectangular layout, +Z up), which
  tests/datagen/test_lighting.py checks against envmaps.lookup with a mirror sphere.
* Camera: datagen.cameras.opengl_to_mitsuba (flip x and z).
Images go to numpy and through eval.imageio (never mi.util.write_bitmap,
whose async writer deadlocked the llvm process here).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from datagen import assets as assets_lib
from datagen import backend
from datagen import cameras
from datagen import materials as mat
from eval.scene import Intrinsics

# Rotation taking Mitsuba's envmap frame (+Y up) to our world (+Z up) such that
# a direction's (u, v) on the map follow datagen.envmaps.direction_to_uv.
ENVMAP_TO_WORLD = np.array([[0.0, 0.0, 1.0, 0.0],
                            [1.0, 0.0, 0.0, 0.0],
                            [0.0, 1.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 1.0]])


@dataclasses.dataclass
class RenderOutput:
  """rgb [H, W, 3] straight (un-premultiplied) linear radiance; alpha [H, W];
  depth [H, W] camera z-depth (0 where empty); normal [H, W, 3] unit world
  shading normal (0 where empty)."""
  rgb: np.ndarray
  alpha: np.ndarray
  depth: np.ndarray
  normal: np.ndarray


def _set_buffer(params, key: str, values: np.ndarray, dtype) -> None:
  """Sets a mesh buffer from numpy in the variant's own array type (JIT or scalar)."""
  params[key] = type(params[key])(np.ascontiguousarray(values, dtype).ravel())


def unpremultiply(rgb: np.ndarray, alpha: np.ndarray, eps: float = 1e-6) -> np.ndarray:
  """rgb / alpha where alpha > eps, else 0 ([H, W, C], [H, W])."""
  a = alpha[..., None]
  return np.where(a > eps, rgb / np.maximum(a, eps), 0.0).astype(np.float32)


class Renderer:
  """Renders assets under equirectangular maps from OpenGL cameras."""

  def __init__(self, variant: str | None = None, max_depth: int = 8, rr_depth: int = 5):
    self.mi = backend.mitsuba(variant)
    self.variant = backend.variant()
    self.max_depth = max_depth
    self.integrator = self.mi.load_dict({
        "type": "aov", "aovs": "depth:depth,normal:sh_normal",
        "image": {"type": "path", "max_depth": int(max_depth), "rr_depth": int(rr_depth), "hide_emitters": True}})
    self._shape_cache: dict = {}
    self._last_scene = None

  # --------------------------------------------------------------------------- scene pieces

  def shapes(self, asset: assets_lib.Asset, cache: bool = True) -> dict:
    """Mitsuba shape objects of an asset, by name (cached by id(asset))."""
    key = id(asset)
    if cache and key in self._shape_cache and self._shape_cache[key][0] is asset:
      return self._shape_cache[key][1]
    out = {}
    for k, part in enumerate(asset.parts):
      out[f"part{k:02d}"] = self._shape(part, f"{asset.name}_{k}")
    if cache:
      self._shape_cache[key] = (asset, out)
      while len(self._shape_cache) > 2:  # the scene's asset and at most one perturbed copy
        self._shape_cache.pop(next(iter(self._shape_cache)))
    return out

  def _shape(self, part: assets_lib.Part, name: str):
    mi = self.mi
    bsdf = mi.load_dict(mat.to_mitsuba(part.material, mi))
    if part.sphere is not None:
      centre, radius = part.sphere
      return mi.load_dict({"type": "sphere", "center": [float(c) for c in centre], "radius": float(radius), "bsdf": bsdf})
    normals = part.normals
    if normals is None and part.smooth:
      normals = assets_lib.vertex_normals(part.vertices, part.faces)
    props = mi.Properties()
    props["bsdf"] = bsdf
    mesh = mi.Mesh(name, len(part.vertices), len(part.faces), props=props,
                   has_vertex_normals=normals is not None, has_vertex_texcoords=part.uvs is not None)
    params = mi.traverse(mesh)
    _set_buffer(params, "vertex_positions", part.vertices, np.float32)
    _set_buffer(params, "faces", part.faces, np.uint32)
    if normals is not None:
      _set_buffer(params, "vertex_normals", normals, np.float32)
    if part.uvs is not None:
      _set_buffer(params, "vertex_texcoords", part.uvs, np.float32)
    params.update()
    return mesh

  def emitter(self, envmap: np.ndarray) -> dict:
    return {"type": "envmap", "bitmap": self.mi.Bitmap(np.ascontiguousarray(envmap, np.float32)),
            "to_world": self.mi.ScalarTransform4f(ENVMAP_TO_WORLD.tolist())}

  def sensor(self, c2w: np.ndarray, intrinsics: Intrinsics, spp: int):
    if abs(intrinsics.fx - intrinsics.fy) > 1e-6 * intrinsics.fx:
      raise ValueError(f"datagen renders square pixels only, got fx={intrinsics.fx}, fy={intrinsics.fy}")
    if abs(intrinsics.cx - intrinsics.width / 2) > 1e-6 or abs(intrinsics.cy - intrinsics.height / 2) > 1e-6:
      raise ValueError("datagen renders centred principal points only")
    fov = np.degrees(2 * np.arctan(0.5 * intrinsics.width / intrinsics.fx))
    return self.mi.load_dict({
        "type": "perspective", "fov": float(fov), "fov_axis": "x", "near_clip": 1e-3, "far_clip": 1e4,
        "to_world": self.mi.ScalarTransform4f(cameras.opengl_to_mitsuba(c2w).tolist()),
        "film": {"type": "hdrfilm", "width": int(intrinsics.width), "height": int(intrinsics.height),
                 "pixel_format": "rgba", "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp)}})

  def scene(self, asset: assets_lib.Asset, envmap: np.ndarray):
    """The Mitsuba scene of the (cached) shapes under a map.

    The most recent scene is reused: for the same asset and a map of the same
    size, the envmap's texels are swapped in place (identical images to a fresh
    scene, tested), which skips rebuilding the acceleration structure (~50-100 ms).
    Older scenes are never rendered again: drjit bakes object instance ids into
    kernels, and going back to an older scene object recompiles (seconds).
    """
    last = self._last_scene
    if last is not None and last[0] is asset:
      if last[1] is envmap:
        return last[2]
      if last[1].shape == envmap.shape:
        params = self.mi.traverse(last[2])
        padded = np.concatenate([envmap[:, -1:], envmap, envmap[:, :1]], axis=1)  # Mitsuba's wrap columns
        params["envmap.data"] = type(params["envmap.data"])(np.ascontiguousarray(padded, np.float32))
        params.update()
        self._last_scene = (asset, envmap, last[2])
        return last[2]
    scene = self.mi.load_dict({"type": "scene", **self.shapes(asset), "envmap": self.emitter(envmap)})
    self._last_scene = (asset, envmap, scene)
    return scene

  def set_normals(self, asset: assets_lib.Asset, normals: list[np.ndarray | None]) -> None:
    """Overwrites the shading normals of the asset's cached meshes in place
    (same objects, so no kernel recompilation); None leaves a part as is."""
    self._last_scene = None
    for shape, n in zip(self.shapes(asset).values(), normals):
      if n is None:
        continue
      params = self.mi.traverse(shape)
      if "vertex_normals" not in params:
        raise ValueError("cannot set normals on an analytic shape; use assets.perturbable(asset)")
      _set_buffer(params, "vertex_normals", n, np.float32)
      params.update()

  # --------------------------------------------------------------------------- rendering

  def render_raw(self, scene, sensor, seed: int, spp: int | None = None) -> np.ndarray:
    """The bare mi.render: the film's channels [H, W, 8] (R G B A depth nx ny nz, premultiplied)."""
    image = self.mi.render(scene, sensor=sensor, integrator=self.integrator, seed=int(seed) & 0x7FFFFFFF,
                           spp=int(spp) if spp else 0)
    out = np.array(image, np.float32)
    if out.shape[-1] != 8:
      raise RuntimeError(f"unexpected film layout: {out.shape[-1]} channels")
    return out

  def render(self, asset: assets_lib.Asset, envmap: np.ndarray, c2w: np.ndarray, intrinsics: Intrinsics,
             spp: int = 16, seed: int = 0) -> RenderOutput:
    raw = self.render_raw(self.scene(asset, envmap), self.sensor(c2w, intrinsics, spp), seed, spp)
    return decode(raw, c2w, intrinsics)


def decode(raw: np.ndarray, c2w: np.ndarray, intrinsics: Intrinsics) -> RenderOutput:
  """Film channels -> straight RGB, alpha, z-depth and unit normals."""
  if not np.all(np.isfinite(raw)):
    bad = int((~np.isfinite(raw)).any(-1).sum())
    raise FloatingPointError(f"renderer produced {bad} non-finite pixels")
  alpha = np.clip(raw[..., 3], 0.0, 1.0)
  rgb = np.maximum(unpremultiply(raw[..., :3], alpha), 0.0)
  ray_t = unpremultiply(raw[..., 4:5], alpha)[..., 0]
  # z-depth = distance along the ray x cos(angle to the optical axis) at the pixel centre.
  h, w = alpha.shape
  i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
  x, y = (i - intrinsics.cx) / intrinsics.fx, (j - intrinsics.cy) / intrinsics.fy
  cos = 1.0 / np.sqrt(1.0 + x * x + y * y)
  depth = (ray_t * cos).astype(np.float32)
  n = unpremultiply(raw[..., 5:8], alpha)
  length = np.linalg.norm(n, axis=-1, keepdims=True)
  normal = np.where(length > 1e-6, n / np.maximum(length, 1e-6), 0.0).astype(np.float32)
  return RenderOutput(rgb=rgb.astype(np.float32), alpha=alpha.astype(np.float32), depth=depth, normal=normal)
