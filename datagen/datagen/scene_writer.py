"""Writes one multi-illumination scene folder in the eval scene format.

Layout (paths relative to the scene folder; <name> = train_000, test_000, ...):
  scene.json
  images/<name>.png        sRGB 8-bit straight RGB (clipped: the tone map)
  masks/<name>.png         8-bit coverage from the renderer's alpha
  linear/<name>.exr        linear straight RGB            (aovs["linear"])
  depth/<name>.exr         camera z-depth, 0 off-object   (aovs["depth"])
  normal/<name>.exr        unit world shading normal      (aovs["normal"])
  lights/light_<k>.exr     the map train frame k saw, rotated as used
  relit_gt/<name>.png|exr  train view under the reference map (extra_images / aovs "relit_gt_linear")
  relit_perturbed/...      same, with smoothly perturbed shading normals

Train frame k is lit by map k; test frames by the reference's (train_000).
Everything is written into a temporary folder renamed into place at the end,
so a scene folder is complete or absent.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from datagen import assets as assets_lib
from datagen import cameras
from datagen import envmaps
from datagen import files
from datagen.config import LIGHT_KINDS, SceneConfig, coerce_scene_config
from eval import imageio
from eval.atomic import atomic_dir, check_output_dir
from eval.errors import InputError
from eval.scene import Bounds, Frame, Scene, save_scene

log = logging.getLogger(__name__)
GENERATOR = "datagen"
MAP_SUFFIXES = (".exr", ".hdr")
COMPLETE_MARKER = "datagen_complete.json"


def _seeds(seed: int) -> dict:
  """Independent generators for each random decision, derived from `seed` only."""
  names = ("asset", "cameras", "lights", "render", "perturb")
  children = np.random.SeedSequence([int(seed), 0xDA7A]).spawn(len(names))
  return dict(zip(names, children))


def _expand_sources(sources) -> list[str]:
  out = []
  for s in sources:
    if s in LIGHT_KINDS:
      out.append(s)
      continue
    p = Path(s)
    if p.is_dir():
      found = sorted(str(q) for q in p.iterdir() if q.suffix.lower() in MAP_SUFFIXES)
      if not found:
        raise InputError(p, f"folder holds no environment maps ({', '.join(MAP_SUFFIXES)})")
      out += found
    elif p.exists():
      out.append(str(p))
    else:
      raise InputError(p, f"light source is neither a procedural kind {LIGHT_KINDS} nor an existing map file or folder")
  return out


class LightSampler:
  """Draws base maps (procedural or user files, validated once) and augments them."""

  def __init__(self, config: SceneConfig, rng):
    self.config, self.rng = config, rng
    self.sources = _expand_sources(config.lights)
    self._files: dict[str, np.ndarray] = {}

  def base(self, source: str) -> np.ndarray:
    cfg = self.config
    if source == "sunsky":
      return envmaps.sunsky(self.rng, cfg.env_height, sun_to_sky=cfg.sun_to_sky)
    if source in envmaps.GENERATORS:
      return envmaps.GENERATORS[source](self.rng, cfg.env_height)
    if source not in self._files:
      self._files[source] = envmaps.load_envmap(source)
    return self._files[source]

  def draw(self, source: str | None = None) -> tuple[np.ndarray, dict]:
    source = source or self.sources[int(self.rng.integers(len(self.sources)))]
    if source not in LIGHT_KINDS:
      source = _expand_sources([source])[0]
    base = self.base(source)
    info = {"source": source if source in LIGHT_KINDS else f"file:{Path(source).name}"}
    if self.config.augment:
      env, aug = envmaps.augment(base, self.rng, exposure_sigma=self.config.exposure_sigma,
                                 white_balance_sigma=self.config.white_balance_sigma)
      info.update(dataclasses.asdict(aug))
    else:
      env = base
    return env, info


def _write_render(root: Path, sub: str, name: str, out, png_bits: int) -> tuple[str, str]:
  """sub/<name>.png (sRGB) and its linear EXR (linear/ for the main images)."""
  png, exr = f"{sub}/{name}.png", f"{'linear' if sub == 'images' else sub}/{name}.exr"
  files.write_linear_and_srgb(root, png, exr, out.rgb, png_bits)
  return png, exr


def write_scene(config, out_dir, seed: int = 0, *, renderer=None, asset: assets_lib.Asset | None = None,
                progress: bool = False, marker: dict | None = None, provenance_extra: dict | None = None,
                overwrite: bool = False) -> Scene:
  """Renders and writes a scene folder. Returns the (re-loaded-valid) Scene.

  config: a SceneConfig, dict, or gin file. seed: decides everything random
  (asset when config.asset_seed is None, poses, maps, sampler seeds).
  marker: written as COMPLETE_MARKER (JSON) last inside the folder; it lets a
  rerun replace the folder. Any other existing out_dir is refused unless overwrite.
  """
  cfg = coerce_scene_config(config)
  out_dir = Path(out_dir)
  check_output_dir(out_dir, COMPLETE_MARKER, overwrite)  # before the renderer compiles
  seeds = _seeds(seed)
  if renderer is None:
    from datagen.render import Renderer  # noqa: PLC0415
    renderer = Renderer(cfg.variant, max_depth=cfg.max_depth)
  if asset is None:
    asset = assets_lib.resolve(cfg.asset, seed if cfg.asset_seed is None else cfg.asset_seed)
    asset = assets_lib.mirror_copy(asset) if cfg.mirror else asset
  if "relit_perturbed" in cfg.extra_sets:
    asset = assets_lib.perturbable(asset)  # same vertex layout for every perturbation
  # Cameras (rejected if inside the object's bounding sphere).
  cam_rng = np.random.default_rng(seeds["cameras"])
  if cfg.camera_distance <= 1.0:
    raise InputError(f"SceneConfig(camera_distance={cfg.camera_distance})",
                     "camera centre is inside the object (assets are normalised to the unit sphere; need distance > 1)")
  fov = cameras.fov_to_fill(cfg.camera_distance, 1.0, cfg.fill)
  intr = cameras.intrinsics_for(fov, cfg.resolution)
  poses = {"train": cameras.sample_poses(cam_rng, cfg.num_train, cfg.camera_distance, cfg.hemisphere),
           "test": cameras.sample_poses(cam_rng, cfg.num_test, cfg.camera_distance, cfg.hemisphere)}
  for split, ps in poses.items():
    for k, c2w in enumerate(ps):
      cameras.check_outside(c2w, 1.0, f"{out_dir} ({split} camera {k})")
  # Lights: one per training frame; the reference (train_000) lights the test split.
  sampler = LightSampler(cfg, np.random.default_rng(seeds["lights"]))
  maps, infos = [], []
  for k in range(1 if cfg.single_light else cfg.num_train):
    env, info = sampler.draw(cfg.reference_light if k == 0 else None)
    maps.append(env)
    infos.append(info)
  light_ids = [f"light_{k:03d}" for k in range(len(maps))]
  render_seeds = seeds["render"].generate_state(3 * (cfg.num_train + cfg.num_test) + 1)
  perturb_rng = np.random.default_rng(seeds["perturb"])
  jobs = [("train", k, 0 if cfg.single_light else k) for k in range(cfg.num_train)]
  jobs += [("test", k, 0) for k in range(cfg.num_test)]
  relit_jobs = [j for j, (split, _, light) in enumerate(jobs) if split == "train" and light != 0]
  # Render order: own-map views, then everything under the reference map back to
  # back (the renderer reuses its last scene), then the perturbed set.
  order = ([("main", j) for j, job in enumerate(jobs) if job[2] != 0]
           + [("main", j) for j, job in enumerate(jobs) if job[2] == 0]
           + ([("relit_gt", j) for j in relit_jobs] if "relit_gt" in cfg.extra_sets else [])
           + ([("relit_perturbed", j) for j, job in enumerate(jobs) if job[0] == "train"]
              if "relit_perturbed" in cfg.extra_sets else []))
  frames: dict[int, Frame] = {}
  bar = None
  if progress:
    from tqdm import tqdm  # noqa: PLC0415
    bar = tqdm(total=len(order), desc=out_dir.name, unit="image", leave=False)
  with atomic_dir(out_dir, COMPLETE_MARKER, marker or {"generator": GENERATOR, "seed": int(seed)},
                  overwrite=overwrite) as tmp:
    for light_id, env, info in zip(light_ids, maps, infos):
      envmaps.save_envmap(tmp / "lights" / f"{light_id}.exr", env)
    for kind, j in order:
      split, k, light = jobs[j]
      name = f"{split}_{k:03d}"
      c2w = poses[split][k]
      if kind == "main":
        out = renderer.render(asset, maps[light], c2w, intr, cfg.spp, int(render_seeds[3 * j]))
        png, exr = _write_render(tmp, "images", name, out, cfg.png_bits)
        imageio.write_png(tmp / "masks" / f"{name}.png", out.alpha[..., None])
        files.write_exr(tmp / "depth" / f"{name}.exr", out.depth[..., None])
        files.write_exr(tmp / "normal" / f"{name}.exr", out.normal)
        frames[j] = Frame(name=name, image=png, intrinsics=intr, camera_to_world=c2w, split=split, color_space="srgb",
                          mask=f"masks/{name}.png", illumination=light_ids[light],
                          is_reference=(split == "train" and k == 0),
                          aovs={"linear": exr, "depth": f"depth/{name}.exr", "normal": f"normal/{name}.exr"})
        if split == "train" and light == 0 and "relit_gt" in cfg.extra_sets:
          # already under the reference map: the view is its own target
          frames[j].extra_images["relit_gt"], frames[j].aovs["relit_gt_linear"] = _write_render(
              tmp, "relit_gt", name, out, cfg.png_bits)
      elif kind == "relit_gt":
        relit = renderer.render(asset, maps[0], c2w, intr, cfg.spp, int(render_seeds[3 * j + 1]))
        frames[j].extra_images["relit_gt"], frames[j].aovs["relit_gt_linear"] = _write_render(
            tmp, "relit_gt", name, relit, cfg.png_bits)
      else:
        bumped = assets_lib.perturb_normals(asset, perturb_rng, cfg.perturb_amplitude_deg, cfg.perturb_frequency)
        renderer.set_normals(asset, [p.normals for p in bumped.parts])
        try:
          relit = renderer.render(asset, maps[0], c2w, intr, cfg.spp, int(render_seeds[3 * j + 2]))
        finally:
          renderer.set_normals(asset, [p.normals for p in asset.parts])
        frames[j].extra_images["relit_perturbed"], frames[j].aovs["relit_perturbed_linear"] = _write_render(
            tmp, "relit_perturbed", name, relit, cfg.png_bits)
      if bar is not None:
        bar.update(1)
    frames = [frames[j] for j in range(len(jobs))]
    import mitsuba  # noqa: PLC0415  (already imported by the renderer; version for provenance)
    scene = Scene(
        root=out_dir, name=cfg.name, frames=frames, bounds=Bounds("sphere", (0.0, 0.0, 0.0), 1.0),
        material_class=asset.material_class,
        provenance={"generator": GENERATOR, "seed": int(seed), "config": cfg.to_dict(), "variant": renderer.variant,
                    "mitsuba": mitsuba.__version__, "asset": asset.describe(), "fov_x_deg": fov,
                    "depth": "camera z-depth (OpenGL -z), 0 off the object", "normal": "unit world-space shading normal",
                    "envmap_convention": "equirectangular, +Z up, u=0.5 looks along +X (datagen.envmaps)",
                    **(provenance_extra or {})},
        illuminations={lid: {"map": f"lights/{lid}.exr", **info} for lid, info in zip(light_ids, infos)})
    save_scene(scene, tmp)
  if bar is not None:
    bar.close()
  return scene
