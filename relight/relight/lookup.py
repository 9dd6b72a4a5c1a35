"""Reference lookup: each view reads the reference view's colours through the visual hull.

A relit view must show the object as the reference light shows it, and the reference view is
the one place that light is seen. On the visual hull of the scene's masks every pixel has a
normal n and, with its viewing direction d, a reflected direction r = d - 2 (d.n) n. Under one
light, a diffuse surface looks alike where n is alike, a mirror where r is alike. So each pixel
of a view takes the reference's colours at the reference pixels of nearby n and of nearby r
(von Mises kernels on the sphere, `kappa`), half each: the object lit by the reference's light,
seen from the view, with no learning, so new lights cost it nothing.

Held-out set of bench/bench_relight_quality.py (2026-12-24, hull normals from 9 masks, kappa
20): 19.84 dB against colour transfer's 17.94 (standard 21.62 / 19.52, mirrors 18.07 / 16.35);
the normal lookup alone 18.92, the reflected-direction lookup alone 19.59; with half the view's
detail added back (DETAIL_GAIN) 19.90 dB / SSIM 0.737 / LPIPS 0.095 against colour transfer's
17.94 / 0.693 / 0.103 (docs/relight_train.md, "Reference lookup").

A normal tells how a matte surface is shaded, not what its albedo is: an object of two materials
read by normal alone mixes them (the demo's red cap and cream body came out pink). So where the
reference sees a pixel's hull point (projected into it, not hidden behind its own hull depth), the
normal kernel also weighs the reference's pixels by their chromaticity's closeness to the
reference's at that point (the albedo guide, CHROMA_SIGMA). Demo scene, 15 views: 20.12 -> 20.82
dB, LPIPS 0.079 -> 0.068; held-out set 19.90 -> 19.91 (its objects are of one albedo each).
A prior does better (`guide_images`: each view rendered under the reference's light by a quick
reconstruction of the raw views with per-image appearance codes, relight.cli --prior): its
chromaticity guides both kernels at every pixel, the points the reference does not see included.
Demo scene: 20.82 -> 21.94 dB, LPIPS 0.068 -> 0.048 (PRIOR_CHROMA_SIGMA).

Where the reference sees no similar direction (kernel weight small against `prior_weight`),
the view keeps its colour-transferred colours; pixels the hull misses keep them too. The
reference comes back as it is. The model (train.reference_lookup_inputs) conditions on these
images and corrects them.

Geometry comes from the scene: cameras, masks and bounds (nerfcast's hull: `view_geometry`).
A scene without masks has no hull: no lookup (`view_geometry` returns None).
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

KAPPA = 20.0  # von Mises concentration: exp(kappa (cos - 1)) is 1/e at 18 degrees
PRIOR_WEIGHT = 1.0  # kernel weight at which the lookup and the view's own colours count alike
# The lookup is a kernel mean, smooth: the view's own detail (its colour-transferred image less
# its masked Gaussian blur of DETAIL_SIGMA_PX pixels at the model's size) is added back at
# DETAIL_GAIN. Held-out set: 19.83 dB / SSIM 0.735 / LPIPS 0.121 without it, 19.88 / 0.736 / 0.094
# with it (gain 1: 19.48 / 0.709 / 0.092; sigma 3: 19.85 / 0.735 / 0.096).
DETAIL_SIGMA_PX = 4.0
DETAIL_GAIN = 0.5
# Albedo guide (reference_pixels): where the reference sees a pixel's hull point, the normal kernel
# also weighs the reference's pixels by how close their chromaticity (rgb / sum, of the colour-
# transferred reference blurred by 1 px) is to the reference's at that point, a Gaussian of
# CHROMA_SIGMA. The normal says how a matte surface is shaded, not what its albedo is: an object
# of two materials read by normal alone mixes them. GUIDE_PRIOR: kernel weight at which the guided
# and unguided normal means count alike (where no reference pixel of that chromaticity has a
# similar normal, the unguided one). Measurements: docs/relight_train.md, "Reference lookup".
CHROMA_SIGMA = 0.05
GUIDE_PRIOR = 1.0
# A prior's albedo guide (guide_images: each view rendered under the reference's light by a quick
# reconstruction of the raw views with per-image appearance codes, launch.demo's baseline): its
# chromaticity at every pixel guides both kernels, where the reference-projected guide covers only
# what the reference sees and only the normal kernel. Demo scene, 15 views: 20.82 -> 21.94 dB, LPIPS
# 0.068 -> 0.048; its reconstruction 21.78 / 0.761 / 0.080 -> 23.24 / 0.798 / 0.047
# (docs/relight_train.md, "The prior's albedo guide").
PRIOR_CHROMA_SIGMA = 0.05
VISIBLE_TOLERANCE_VOXELS = 1.5  # a point this far behind the reference's own hull depth is still seen
MAX_KEYS = 4096  # reference pixels read at most (a 512 px reference is subsampled evenly)
QUERY_CHUNK = 8192


def view_geometry(scene, image_size: int, views=None, reference: int | None = None):
  """(normals, directions, hit) of every training view at `image_size`, or None without masks;
  with `reference`, (normals, directions, hit, reference_pixels).

  scene: an eval.scene.Scene or its folder. views: training-view indices (the reference among
  them) whose masks alone carve the hull, and whose geometry comes back in that order; None: all.
  normals, directions [V, S, S, 3] unit (world
  space; the hull's outward normal where the pixel's ray enters it), hit [V, S, S] bool (the
  ray enters the hull and has a normal). Pixel blocks of a larger scene are averaged.
  reference: the index (among the returned views) of the view whose pixels reference_pixels
  [V, S, S, 2] gives: where each pixel's hull point (the ray's entry) projects in that view at
  `image_size`, (x, y) with pixel (i, j) covering [j, j + 1) x [i, i + 1); NaN where the
  reference does not see that point (hidden behind its own hull depth by more than
  VISIBLE_TOLERANCE_VOXELS, outside its image, or the ray enters no hull).
  """
  from eval import cameras
  from nerfcast import data as nerf_data
  quiet = logging.getLogger(nerf_data.__name__)
  level = quiet.level
  quiet.setLevel(logging.ERROR)  # the empty-space message is the reconstruction's, not ours
  try:
    folder = scene if isinstance(scene, (str, Path)) else scene.root
    data = nerf_data.SceneData(folder, nerf_data.DataConfig(), load_test=False, train_views=views)
    if data.hull is None:
      return None
    rays = data.train.rays
    normals, depth = data.hull_entry(rays)  # one march gives both; depth is finite where a normal is
  finally:
    quiet.setLevel(level)
  normals, directions = np.asarray(normals, np.float64), np.asarray(rays["directions"], np.float64)
  v, h, w = normals.shape[:3]
  if h != w or h % image_size:
    raise ValueError(f"views of {w}x{h} cannot be box-averaged to {image_size} px")
  f = h // image_size
  pool = lambda x: x.reshape(v, image_size, f, image_size, f, -1).mean(axis=(2, 4))
  entered = np.linalg.norm(normals, axis=-1, keepdims=True) > 0.5  # [V, H, W, 1]
  hit = pool(entered.astype(np.float64))[..., 0] > 0.999
  unit = lambda x: x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
  geometry = unit(pool(normals)).astype(np.float32), unit(pool(directions)).astype(np.float32), hit
  if reference is None:
    return geometry
  points = pool(np.asarray(rays["origins"], np.float64) + np.where(entered, depth[..., None], 0.0) * directions)
  split = data.train_split
  lo, hi = data.box()
  tolerance = VISIBLE_TOLERANCE_VOXELS * float(np.max((np.asarray(hi) - np.asarray(lo)) / data.config.hull_resolution))
  intrinsics = np.asarray(split.intrinsics[reference], np.float64).copy()
  intrinsics[:2, :] *= image_size / w
  project = lambda p: cameras.project_points(intrinsics, split.camera_to_world[reference], p.reshape(-1, 3))
  _, ref_depth = project(points[reference])
  ref_depth = np.where(hit[reference].ravel(), ref_depth, np.inf).reshape(image_size, image_size)
  pixels = np.full((v, image_size, image_size, 2), np.nan, np.float32)
  for i in range(v):
    xy, z = project(points[i])
    col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    inside = hit[i].ravel() & (z > 0) & (col >= 0) & (col < image_size) & (row >= 0) & (row < image_size)
    seen = np.zeros_like(inside)
    seen[inside] = z[inside] <= ref_depth[row[inside], col[inside]] + tolerance
    pixels[i].reshape(-1, 2)[seen] = xy[seen]
  return geometry + (pixels,)


def reflected(directions, normals):
  """r = d - 2 (d.n) n: [..., 3] for unit d, n [..., 3]."""
  return directions - 2.0 * np.sum(directions * normals, -1, keepdims=True) * normals


def chromaticity(colors):
  """rgb / (r + g + b) [..., 3] of colours [..., 3] in [0, 1] (sums under 0.05, near black, count as 0.05)."""
  return colors / np.maximum(colors.sum(-1, keepdims=True), 0.05)


def _kernel_mean(queries, keys, values, kappa, guide=None):
  """Von Mises-weighted mean of values [K, C] at queries [Q, 3] -> (mean [Q, C], weight [Q, 1]).

  guide: (query_chroma [Q, 3], key_chroma [K, 3], sigma): the weights also fall off as a Gaussian
  of sigma in chromaticity distance."""
  means, weights = [], []
  for start in range(0, len(queries), QUERY_CHUNK):
    w = np.exp(kappa * (queries[start:start + QUERY_CHUNK] @ keys.T - 1.0))
    if guide is not None:
      query_chroma, key_chroma, sigma = guide
      d2 = np.sum((query_chroma[start:start + QUERY_CHUNK, None, :] - key_chroma[None]) ** 2, -1)
      w = w * np.exp(-d2 / (2.0 * sigma * sigma))
    total = w.sum(1, keepdims=True)
    means.append((w @ values) / np.maximum(total, 1e-30))
    weights.append(total)
  return np.concatenate(means), np.concatenate(weights)


# With `context`, a view's lookup is these four images (channels-last, 3 each): the lookup, then
# what the model may weigh differently by material (UNetConfig.context_sets = 3): the normal
# lookup and the reflected-direction lookup (each under the same trust and detail; their mean is
# the lookup), and the colour-transferred view itself.
CONTEXT_PARTS = ("lookup", "normal lookup", "reflected lookup", "colour transfer")


def lookup_channels(context: bool) -> int:
  """Channels of a view's lookup: 3, or 3 per CONTEXT_PARTS with `context`."""
  return 3 * (len(CONTEXT_PARTS) if context else 1)


def reference_lookup(colors, masks, normals, directions, hit, reference: int, kappa: float = KAPPA,
                     prior_weight: float = PRIOR_WEIGHT, detail_sigma: float = DETAIL_SIGMA_PX,
                     detail_gain: float = DETAIL_GAIN, context: bool = False, reference_pixels=None,
                     chroma_sigma: float = CHROMA_SIGMA, guide_images=None):
  """Every view's foreground read from the reference's (see module doc).

  colors [V, S, S, 3] in [0, 1] (the colour-transferred views: what a pixel keeps where the
  reference has nothing to give), masks [V, S, S] coverage, normals, directions [V, S, S, 3]
  unit, hit [V, S, S] bool (view_geometry). -> [V, S, S, 3] in [0, 1]; view `reference` and
  the background unchanged. detail_sigma, detail_gain: the view's own detail added back (see
  DETAIL_SIGMA_PX); gain 0 leaves it out. context: [V, S, S, 12], the CONTEXT_PARTS.
  reference_pixels [V, S, S, 2] (view_geometry with `reference`): the albedo guide of the normal
  kernel (CHROMA_SIGMA; None or chroma_sigma 0: none).
  guide_images [V, S, S, 3] in [0, 1]: the prior's albedo guide (PRIOR_CHROMA_SIGMA): every view
  as a reconstruction renders it under the reference's light; its chromaticity guides both
  kernels at every pixel, in place of reference_pixels' guide.
  """
  colors = np.asarray(colors, np.float64)
  masks = np.clip(np.asarray(masks, np.float64), 0.0, 1.0)
  if guide_images is not None:
    guide_images = np.asarray(guide_images, np.float64)
    if guide_images.shape != colors.shape:
      raise ValueError(f"guide_images {guide_images.shape}: one image per view, {colors.shape}")
    if not np.isfinite(guide_images).all():
      raise ValueError("guide_images are not finite")
    guide_images = np.clip(guide_images, 0.0, 1.0)
  normals, directions = np.asarray(normals, np.float64), np.asarray(directions, np.float64)
  refl = reflected(directions, normals)
  keys = np.flatnonzero(((masks[reference] > 0.5) & hit[reference]).ravel())
  out = colors.copy()
  parts = [colors.copy(), colors.copy()]  # by the normal, by the reflected direction
  finish = lambda: (np.concatenate([np.clip(x, 0.0, 1.0) for x in [out] + parts + [colors]], -1) if context
                    else np.clip(out, 0.0, 1.0))
  if len(keys) == 0:
    return finish()
  keys = keys[np.linspace(0, len(keys) - 1, min(len(keys), MAX_KEYS)).round().astype(int)]
  ref_n, ref_r = normals[reference].reshape(-1, 3)[keys], refl[reference].reshape(-1, 3)[keys]
  ref_c = colors[reference].reshape(-1, 3)[keys]
  prior_chroma = None  # with guide_images its guide replaces reference_pixels'
  if guide_images is not None or (reference_pixels is not None and chroma_sigma > 0):
    from relight.conditioning import masked_blur
    ref_chroma = chromaticity(np.asarray(masked_blur(colors[reference:reference + 1], masks[reference:reference + 1],
                                                     1.0), np.float64)[0])
    key_chroma = ref_chroma.reshape(-1, 3)[keys]
    if guide_images is not None:
      prior_chroma = chromaticity(np.asarray(masked_blur(guide_images, masks, 1.0), np.float64))
  others = np.arange(len(colors)) != reference
  detail = np.zeros_like(colors)
  if detail_gain > 0 and others.any():
    from relight.conditioning import masked_blur
    detail[others] = detail_gain * (colors[others] - np.asarray(masked_blur(colors[others], masks[others],
                                                                            detail_sigma), np.float64))
  for v in range(len(colors)):
    if v == reference:
      continue
    where = (masks[v] > 0) & hit[v]  # only the pixels the result keeps are looked up
    if not where.any():
      continue
    n_q, r_q = normals[v][where], refl[v][where]
    by_n, _ = _kernel_mean(n_q, ref_n, ref_c, kappa)
    by_r, w_r = _kernel_mean(r_q, ref_r, ref_c, kappa)
    if prior_chroma is not None:
      guide = (prior_chroma[v][where], key_chroma, PRIOR_CHROMA_SIGMA)
      for by, queries, ref_q in ((by_n, n_q, ref_n), (by_r, r_q, ref_r)):
        guided, w_g = _kernel_mean(queries, ref_q, ref_c, kappa, guide)
        by[:] = (w_g * guided + GUIDE_PRIOR * by) / (w_g + GUIDE_PRIOR)
    elif reference_pixels is not None and chroma_sigma > 0:
      xy = reference_pixels[v][where]
      seen = np.flatnonzero(np.all(np.isfinite(xy), -1))
      col, row = xy[seen].astype(np.int64).T
      on_object = masks[reference][row, col] > 0.99  # the point lies on the reference's object, not its edge
      seen, col, row = seen[on_object], col[on_object], row[on_object]
      if len(seen):
        guided, w_g = _kernel_mean(n_q[seen], ref_n, ref_c, kappa,
                                   (ref_chroma[row, col], key_chroma, chroma_sigma))
        by_n[seen] = (w_g * guided + GUIDE_PRIOR * by_n[seen]) / (w_g + GUIDE_PRIOR)
    # Trust follows the reflected lookup's weight (min(w_n, w_r) trusted the normal lookup less and
    # kept more colour transfer: 19.47 dB against 19.83 on the held-out set).
    trust = masks[v][where][:, None] * w_r / (w_r + prior_weight)
    looked_up = 0.5 * (by_n + by_r) + detail[v][where]
    out[v][where] = trust * looked_up + (1.0 - trust) * colors[v][where]
    for part, by in zip(parts, (by_n, by_r)):
      part[v][where] = trust * (by + detail[v][where]) + (1.0 - trust) * colors[v][where]
  return finish()


CACHE_VERSION = 3  # 3: the albedo guide
# Written first into a cache folder: a folder holding other files than ours is refused, never written into.
CACHE_MARKER = "relight_lookup_cache.json"


def claim_cache(cache_dir) -> Path:
  """The cache folder, made and marked as ours; an existing folder of someone else's files is an
  InputError naming it (eval.atomic.claim_output_dir)."""
  from eval.atomic import claim_output_dir
  return claim_output_dir(cache_dir, CACHE_MARKER, marker_data={"command": "relight.lookup"},
                          overwrite_does="write lookup files into it")


def _cache_file(cache_dir, scene_root: Path, image_size: int, views=None, context=False, guide_images=None) -> Path:
  """One file per (scene, size, views, lookup settings, prior guide); the scene file's size and
  mtime are in the key, so a re-rendered scene is looked up again."""
  import hashlib
  stat = (scene_root / "scene.json").stat()
  key = json.dumps([str(scene_root.resolve()), image_size, KAPPA, PRIOR_WEIGHT, MAX_KEYS, DETAIL_SIGMA_PX,
                    DETAIL_GAIN, CHROMA_SIGMA, GUIDE_PRIOR, VISIBLE_TOLERANCE_VOXELS, CACHE_VERSION,
                    stat.st_size, stat.st_mtime_ns] + ([] if views is None else [[int(v) for v in views]])
                   + (["context"] if context else [])
                   + ([] if guide_images is None else
                      [PRIOR_CHROMA_SIGMA,
                       hashlib.sha1(np.ascontiguousarray(guide_images, np.float32).tobytes()).hexdigest()]))
  return Path(cache_dir) / f"{scene_root.name}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npy"


def scene_lookup(scene_root, inputs, masks, reference: int, *, cache_dir=None, views=None, context=False,
                 guide_images=None):
  """The conditioning images of a scene's training views: each view colour-transferred to the
  reference (relight.data.color_transferred), then read from the reference through the hull
  (reference_lookup). inputs [V, S, S, 3] in [-1, 1] at the model's size S, masks [V, S, S].
  -> [V, S, S, 3] float32 in [-1, 1] ([V, S, S, 12] with `context`: CONTEXT_PARTS). A scene
  without masks (no hull) gets colour transfer only.

  views: the training-view indices (`reference` among them) that are looked up together, on the
  hull of their masks alone: inputs and masks are then those views', in that order, and
  `reference` indexes the scene's views. None: every view, on the hull of all.
  cache_dir: where results are kept between calls (a training run's folder: each scene is
  looked up once, not once an epoch); None computes every time.
  guide_images [V, S, S, 3] in [0, 1]: the prior's albedo guide (reference_lookup), those views'.
  """
  from relight import data as data_lib
  scene_root = Path(scene_root)
  size = int(np.shape(inputs)[1])
  if views is not None:
    views = [int(v) for v in views]
    if len(views) != len(inputs) or reference not in views:
      raise ValueError(f"views {views}: one index per input view ({len(inputs)}), the reference {reference} among them")
  local_reference = reference if views is None else views.index(reference)
  path = _cache_file(cache_dir, scene_root, size, views, context, guide_images) if cache_dir is not None else None
  if path is not None and path.exists():
    try:
      cached = np.load(path)
      if cached.shape == np.shape(inputs)[:3] + (lookup_channels(context),):
        return cached
    except (OSError, ValueError):
      pass  # a damaged cache file is computed again and replaced
  colors = (data_lib.color_transferred(np.asarray(inputs), masks, local_reference).astype(np.float64) + 1.0) / 2.0
  geometry = view_geometry(scene_root, size, views, reference=local_reference)
  if geometry is None:
    looked_up = np.concatenate([colors] * len(CONTEXT_PARTS), -1) if context else colors
  else:
    normals, directions, hit, reference_pixels = geometry
    looked_up = reference_lookup(colors, masks, normals, directions, hit, local_reference, context=context,
                                 reference_pixels=reference_pixels, guide_images=guide_images)
  out = (looked_up * 2.0 - 1.0).astype(np.float32)
  if path is not None:
    claim_cache(path.parent)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
      np.save(f, out)
    os.replace(tmp, path)
  return out


def group_lookups(scene_root, inputs, masks, reference: int, group_size: int, *, cache_dir=None,
                  context=False):
  """Every view looked up with its relighting group only (relight.cli.relight_groups: the
  reference and up to group_size - 1 others), on the hull of that group's masks: what a model
  given just those views has. inputs [V, S, S, 3] in [-1, 1], masks [V, S, S] -> [V, S, S, 3]
  float32 in [-1, 1] (the reference as scene_lookup gives it; [V, S, S, 12] with `context`)."""
  from relight.cli import relight_groups
  inputs, masks = np.asarray(inputs), np.asarray(masks)
  out = np.empty(inputs.shape[:3] + (lookup_channels(context),), np.float32)
  for group in relight_groups(len(inputs), reference, group_size):
    out[group] = scene_lookup(scene_root, inputs[group], masks[group], reference, cache_dir=cache_dir, views=group,
                              context=context)
  return out


def main(argv=None) -> int:
  """python -m relight.lookup --dataset D --image-size 64 --cache DIR [--shard i --num-shards n]:
  fills a training run's lookup cache ahead of training (the trainer's `train.lookup_cache`),
  shards in parallel processes."""
  import argparse
  from eval.errors import int_at_least, run_cli
  p = argparse.ArgumentParser(prog="python -m relight.lookup", description=main.__doc__)
  p.add_argument("--dataset", type=Path, required=True, nargs="+")
  p.add_argument("--image-size", type=int_at_least(1), required=True)
  p.add_argument("--cache", type=Path, required=True)
  p.add_argument("--shard", type=int_at_least(0), default=0)
  p.add_argument("--num-shards", type=int_at_least(1), default=1)
  p.add_argument("--context", action="store_true",
                 help="the lookup's context parts too (CONTEXT_PARTS; a run with train.lookup_context_inputs)")
  a = p.parse_args(argv)

  def run():
    from tqdm import tqdm
    from relight import data as data_lib
    paths = [s for d in a.dataset for s in data_lib.dataset_scene_paths(d)][a.shard::a.num_shards]
    claim_cache(a.cache)  # before any work: a folder of someone else's files is refused
    for path in tqdm(paths, desc=f"reference lookup shard {a.shard}/{a.num_shards}"):
      data_lib.load_scene_arrays(path, a.image_size, reference_lookup=True, lookup_cache=a.cache,
                                 lookup_context=a.context)
    return 0
  return run_cli(run)


if __name__ == "__main__":
  import sys
  sys.exit(main())
