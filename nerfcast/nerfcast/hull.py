"""Empty-space skipping from masks: the visual hull and the ray intervals inside it.

An object scene with masks says, in every training view, which pixels see
nothing: no sample along such a pixel's ray needs the field. `carve` keeps the
voxels of the object box whose centres project onto the (dilated) mask in
every view that sees them (a view a voxel falls outside or behind does not
carve it); a centre may land as far off the mask as the voxel's projected
half-diagonal plus `margin_px`, so the hull keeps every voxel that overlaps
the object, even at the silhouette's edge. `grow` dilates the occupancy by one
voxel (done once, where a scene's hull is set); `hull_intervals` marches each ray
through that grown grid and narrows its [near, far] to the first and last occupied
voxel (with a march step of padding each side); a ray that meets no occupied voxel
gets an empty interval (near = far), which renders as the known background.

`soft_hull` is the hull's smooth twin for normals: at each voxel the least coverage, over the
views, of the (anti-aliased, bilinearly read) masks where its centre projects; its 1/2 level lies
within a fraction of a pixel of every silhouette, where the carved hull is a voxel-and-margin
staircase. `hull_normals` marches either.

Everything here is numpy, run once when a scene is loaded. Carving takes seconds
(3 s at 16 views, 8 s at 64), so a run keeps its hull in `hull.npz` (`read_cache`,
`write_cache`), keyed by a hash of everything the carve reads (`cache_key`).
"""
from __future__ import annotations

import hashlib
import logging
import zipfile

import numpy as np

from eval import cameras
from eval.atomic import atomic_path

log = logging.getLogger(__name__)

# Part of every cache key: bump it when `carve` changes what it returns.
CARVE_VERSION = "carve-1"


def _voxel_centres(box_min, box_max, resolution: int) -> np.ndarray:
  """[R, R, R, 3] centres of the box's voxels (index order x, y, z)."""
  lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
  axes = [lo[d] + (np.arange(resolution) + 0.5) * (hi[d] - lo[d]) / resolution for d in range(3)]
  return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def _dilate(mask: np.ndarray) -> np.ndarray:
  """Binary dilation of an n-d bool array by the 3^n cube (one voxel or pixel, diagonals too)."""
  padded = np.pad(mask, 1)
  out = np.zeros_like(mask)
  for offset in np.ndindex(*(3,) * mask.ndim):
    out |= padded[tuple(slice(o, o + n) for o, n in zip(offset, mask.shape))]
  return out


def _pixel_distance(mask: np.ndarray, cap: int) -> np.ndarray:
  """Chessboard distance in pixels from each pixel of [H, W] bool to the mask (capped at `cap`)."""
  dist = np.where(mask, 0, cap).astype(np.int32)
  grown = mask.copy()
  for d in range(1, cap):
    nxt = _dilate(grown)
    dist[nxt & ~grown] = d
    grown = nxt
  return dist


def _in_image(xy, depth, height: int, width: int) -> np.ndarray:
  """Whether points projected to pixel coordinates xy [P, 2] at depth [P] lie in front of the
  camera and inside its [height, width] image -> [P] bool."""
  return (depth > 1e-6) & (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)


def carve(masks, intrinsics, camera_to_world, box_min, box_max, resolution: int = 64,
          margin_px: float = 1.0) -> np.ndarray:
  """Visual hull occupancy [R, R, R] bool of the box from N views' masks [N, H, W]."""
  masks = np.asarray(masks) > 0.5
  centres = _voxel_centres(box_min, box_max, resolution).reshape(-1, 3)
  voxel = float(np.max((np.asarray(box_max) - np.asarray(box_min)) / resolution))
  keep = np.ones(len(centres), bool)
  for mask, k, c2w in zip(masks, intrinsics, camera_to_world):
    h, w = mask.shape
    xy, depth = cameras.project_points(k, c2w, centres)
    col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    seen = _in_image(xy, depth, h, w)
    # Each voxel's projected half-diagonal, in pixels: how far off the mask its
    # centre may land while the voxel still overlaps it.
    focal = float(max(k[0, 0], k[1, 1]))
    reach = focal * 0.5 * np.sqrt(3.0) * voxel / np.maximum(depth[seen], 1e-6) + margin_px
    cap = int(np.ceil(min(np.max(reach, initial=0.0), max(h, w)))) + 1
    dist = _pixel_distance(mask, cap)
    hit = np.zeros(len(centres), bool)
    hit[seen] = dist[row[seen], col[seen]] <= np.ceil(reach)
    keep &= ~seen | hit
  return keep.reshape((resolution,) * 3)


def _bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
  """image [H, W] at pixel coordinates xy [P, 2] (pixel (i, j)'s centre at (j + 1/2, i + 1/2),
  as `carve` reads them; the border pixels extend outward) -> [P]."""
  h, w = image.shape
  x, y = xy[:, 0] - 0.5, xy[:, 1] - 0.5
  x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
  fx, fy = x - x0, y - y0

  def at(i, j):
    return image[np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)]

  return ((1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x0 + 1))
          + fy * ((1 - fx) * at(y0 + 1, x0) + fx * at(y0 + 1, x0 + 1)))


def soft_hull(masks, intrinsics, camera_to_world, box_min, box_max, occupancy) -> np.ndarray:
  """The soft hull [R, R, R] float in [0, 1] of N views' masks [N, H, W] (coverage in [0, 1]).

  At each voxel of `occupancy` (the carved hull, [R, R, R] bool): the least mask coverage over
  the views whose image its centre projects into (bilinear between pixel centres); 1 where no view
  sees it. Voxels outside `occupancy` are 0: some view sees them over a pixel off its mask. The
  1/2 level set is the silhouettes' cone intersection to a fraction of a pixel, so its normals
  (`hull_normals`) follow the object where the carved hull's follow the voxels.
  """
  occupancy = np.asarray(occupancy, bool)
  resolution = occupancy.shape[0]
  centres = _voxel_centres(box_min, box_max, resolution).reshape(-1, 3)
  inside = np.flatnonzero(occupancy.reshape(-1))
  pts = centres[inside]
  least = np.ones(len(pts))
  for mask, k, c2w in zip(np.asarray(masks, np.float64), intrinsics, camera_to_world):
    h, w = mask.shape
    xy, depth = cameras.project_points(k, c2w, pts)
    seen = _in_image(xy, depth, h, w)
    least[seen] = np.minimum(least[seen], _bilinear(mask, xy[seen]))
  out = np.zeros(centres.shape[0])
  out[inside] = least
  return out.reshape(occupancy.shape)


def grow(occupancy) -> np.ndarray:
  """The occupancy [R, R, R] grown by one voxel (diagonals too): what `hull_intervals` marches.

  Marching the grown grid finds every ray that enters an occupied voxel, even at a
  corner: the grown block holds a ball of one voxel around each of its points, so
  the ray spends over a voxel in it (more than a march step), on both sides of
  every occupied point it crosses.
  """
  return _dilate(np.asarray(occupancy, bool))


def hull_intervals(grown, box_min, box_max, origins, directions, near, far,
                   chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
  """Per-ray [near, far] narrowed to the occupied voxels of the grown grid.

  grown [R, R, R] bool over the box: `grow(occupancy)`; origins, directions [P, 3];
  near, far [P, 1] -> near, far [P, 1] float32 (near = far for rays that meet no
  occupied voxel). Samples each ray at near + (k + 1/2) * (half a voxel), k = 0, 1, ...
  before far; only the samples within the box are looked at.
  """
  occ = np.asarray(grown, bool)
  res = np.asarray(occ.shape)
  flat_occ = occ.ravel()
  strides = np.asarray([res[1] * res[2], res[2], 1])
  lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
  cell = (hi - lo) / res
  step = 0.5 * float(np.min(cell))
  near = np.asarray(near, np.float64).reshape(-1)
  far = np.asarray(far, np.float64).reshape(-1)
  o = np.asarray(origins, np.float64).reshape(-1, 3)
  d = np.asarray(directions, np.float64).reshape(-1, 3)
  out_near, out_far = near.copy(), near.copy()
  # The samples k_first..k_last of a ray span its chord through the box grown by a step, one
  # more each side (a sample on a face, rounded, is never lost); the others lie outside the
  # grid. Marching just those is 5x faster on the gold knot's 64 views (5.4 -> 1.0 s), and
  # gives the same intervals to the bit: the same samples (the same float t) decide.
  with np.errstate(divide="ignore", invalid="ignore"):  # d = 0 on an axis: +-inf (nan if on the plane)
    t_lo, t_hi = (lo - step - o) / d, (hi + step - o) / d
    t_enter = np.nanmax(np.minimum(t_lo, t_hi), -1)
    t_exit = np.nanmin(np.maximum(t_lo, t_hi), -1)
  k_first = np.maximum(np.floor((np.maximum(t_enter, near) - near) / step - 0.5) - 1, 0)
  k_last = np.ceil((np.minimum(t_exit, far) - near) / step - 0.5) + 1
  count = np.where(np.isfinite(k_last) & (k_last >= k_first), k_last - k_first + 1, 0)
  todo = np.nonzero(count > 0)[0]
  todo = todo[np.argsort(count[todo], kind="stable")]  # chunks of rays with alike counts
  for s in range(0, len(todo), chunk):
    rays = todo[s:s + chunk]
    n, f = near[rays], far[rays]
    num = int(count[rays].max())
    t = n[:, None] + (k_first[rays, None] + np.arange(num) + 0.5) * step  # [C, K]; k whole numbers
    valid = t < f[:, None]
    flat = np.zeros(t.shape, np.int64)
    for axis in range(3):
      i = np.floor((o[rays, None, axis] + t * d[rays, None, axis] - lo[axis]) / cell[axis]).astype(np.int64)
      valid &= (i >= 0) & (i < res[axis])
      flat += np.clip(i, 0, res[axis] - 1) * strides[axis]
    occupied = valid & flat_occ[flat]
    any_hit = occupied.any(-1)
    first = np.argmax(occupied, -1)
    last = num - 1 - np.argmax(occupied[:, ::-1], -1)
    row = np.arange(len(rays))
    t_first = np.maximum(t[row, first] - step, n)
    t_last = np.minimum(t[row, last] + step, f)
    out_near[rays] = np.where(any_hit, t_first, n)
    out_far[rays] = np.where(any_hit, np.maximum(t_last, t_first), n)
  return out_near.astype(np.float32)[:, None], out_far.astype(np.float32)[:, None]


def cache_key(masks, intrinsics, camera_to_world, box_min, box_max, resolution: int,
              margin_px: float) -> str:
  """sha256 (hex) of everything `carve` reads: the binarised masks, cameras, box and settings."""
  masks = np.asarray(masks) > 0.5
  h = hashlib.sha256(CARVE_VERSION.encode())
  h.update(repr((masks.shape, int(resolution), float(margin_px))).encode())
  h.update(np.packbits(masks).tobytes())
  for a in (intrinsics, camera_to_world, box_min, box_max):
    h.update(np.ascontiguousarray(a, np.float64).tobytes())
  return h.hexdigest()


def read_cache(path, key: str, resolution: int) -> np.ndarray | None:
  """The cached occupancy [R, R, R] if `path` holds one under `key`, else None.

  A missing file, another key (the scene, cameras or settings changed) or a file
  that cannot be read as a cache (logged, naming it) all return None: carve again.
  """
  try:
    with np.load(path, allow_pickle=False) as f:
      saved_key, occ = str(f["key"]), np.asarray(f["occupancy"])
  except FileNotFoundError:
    return None
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
    log.warning("hull cache %s is unreadable (%s: %s); carving the hull again", path, type(e).__name__, e)
    return None
  if occ.dtype != bool or occ.shape != (resolution,) * 3:
    log.warning("hull cache %s holds a %s %s grid, not %d^3 bool; carving the hull again",
                path, occ.dtype, occ.shape, resolution)
    return None
  if saved_key != key:
    log.info("hull cache %s is for other masks, cameras or settings; carving the hull again", path)
    return None
  return occ


def write_cache(path, key: str, occupancy) -> None:
  """Writes the occupancy under `key` to `path` atomically (temporary file, then rename)."""
  with atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      np.savez(f, key=np.asarray(key), occupancy=np.asarray(occupancy, bool))


def _blur(volume: np.ndarray, sigma: float) -> np.ndarray:
  """Separable Gaussian blur of [R, R, R] (zero outside the box), sigma in voxels."""
  radius = max(int(np.ceil(3 * sigma)), 1)
  x = np.arange(-radius, radius + 1, dtype=np.float64)
  kernel = np.exp(-0.5 * (x / sigma) ** 2)
  kernel /= kernel.sum()
  out = np.asarray(volume, np.float64)
  for axis in range(3):
    padded = np.pad(out, [(radius, radius) if a == axis else (0, 0) for a in range(3)])
    out = sum(w * np.take(padded, np.arange(i, i + out.shape[axis]), axis=axis) for i, w in enumerate(kernel))
  return out


def _trilinear(volume: np.ndarray, idx: np.ndarray) -> np.ndarray:
  """volume [R, R, R, ...] at continuous voxel coordinates idx [P, 3] (centre of voxel i at i;
  clamped at the border) -> [P, ...]."""
  res = np.asarray(volume.shape[:3])
  idx = np.clip(idx, 0, res - 1)
  i0 = np.minimum(np.floor(idx).astype(np.int64), res - 2)
  f = idx - i0
  out = 0.0
  for corner in np.ndindex(2, 2, 2):
    c = np.asarray(corner)
    w = np.prod(np.where(c == 1, f, 1 - f), -1)
    v = volume[i0[:, 0] + c[0], i0[:, 1] + c[1], i0[:, 2] + c[2]]
    out = out + (w.reshape((-1,) + (1,) * (v.ndim - 1)) * v)
  return out


def hull_normals(occupancy, box_min, box_max, origins, directions, near, far, sigma: float = 1.5,
                 chunk: int = 16384, return_depth: bool = False):
  """Outward unit normals [P, 3] of the smoothed hull where each ray enters it (zero: no entry);
  with `return_depth`, also the ray distance [P] to that entry (inf: no entry).

  The occupancy [R, R, R] (the carved hull, bool, or `soft_hull`'s coverage) is blurred by a
  Gaussian of `sigma` voxels; a ray enters where the blur first exceeds 1/2, marched from
  `near` (rays already narrowed by `hull_intervals`, so the crossing lies within a few voxels)
  at a quarter voxel; its normal is -grad(blur) there. Carving's facets are a voxel or two wide, so the blur
  is what makes these normals follow the object's silhouettes rather than the voxels.
  """
  lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
  res = np.asarray(np.shape(occupancy))
  cell = (hi - lo) / res
  blur = _blur(np.asarray(occupancy, np.float64), sigma)
  grad = np.stack(np.gradient(blur, *cell), -1)  # [R, R, R, 3]
  step = 0.25 * float(np.min(cell))
  # The crossing lies within about sigma + 1 voxels of near along the surface normal; an oblique
  # ray runs further before it, so the march goes 6 (sigma + 1) voxels.
  num = int(np.ceil(6 * (sigma + 1) / 0.25))
  near = np.asarray(near, np.float64).reshape(-1)
  far = np.asarray(far, np.float64).reshape(-1)
  out = np.zeros((len(near), 3), np.float32)
  depth = np.full(len(near), np.inf)
  # The march goes in blocks of a voxel and a half; a ray leaves it at the block where it
  # first crosses, and most cross in the first one or two (hull_intervals' near lies on the
  # grown hull, a voxel out), so the whole march is paid by few rays. Same samples, same result.
  block = 6
  for s in range(0, len(near), chunk):
    rows = np.arange(s, min(s + chunk, len(near)))
    for k0 in range(0, num, block):
      if not len(rows):
        break
      t = near[rows, None] + np.arange(k0, min(k0 + block, num)) * step  # [C, k]
      pts = origins[rows, None, :].astype(np.float64) + t[..., None] * directions[rows, None, :]
      idx = ((pts - lo) / cell - 0.5).reshape(-1, 3)
      inside = (t < far[rows, None]) & (_trilinear(blur, idx).reshape(t.shape) > 0.5)
      hit = inside.any(-1)
      first = np.argmax(inside, -1)
      p = pts[np.arange(len(t)), first][hit]
      depth[rows[hit]] = t[np.arange(len(t)), first][hit]
      g = _trilinear(grad, (p - lo) / cell - 0.5)
      norm = np.linalg.norm(g, axis=-1, keepdims=True)
      out[rows[hit]] = np.where(norm > 0, -g / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
      # A ray whose interval ends inside this block never crosses later.
      rows = rows[~hit & (t[:, -1] < far[rows])]
  return (out, depth) if return_depth else out
