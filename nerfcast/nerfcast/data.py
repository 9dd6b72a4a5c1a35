"""Ray datasets from a scene folder (the eval scene format).

Which images a run fits is `image_set`: None for each training frame's own
image (the raw, variously lit photos: the baselines' input), the name of an
`extra_images` set of the same frames (e.g. "relit_gt": ground-truth relit
views), or, for relight's harmonised output, that output scene folder itself
passed as the scene (relight writes a full scene). Test views are always the
test frames' own images: they are lit like the reference frame.

Determinism: the ray order of epoch e is a permutation drawn from
numpy's PCG64 seeded with (seed, e), and batch s covers positions
[s*B, (s+1)*B) of the concatenated epochs. The iterator's whole state is
therefore (seed, next step): saved with every checkpoint, it makes a resumed
run read exactly the batches an uninterrupted one would. Hosts read disjoint,
contiguous slices of every global batch (sharding.local_batch_slice), so the
global batch does not depend on the number of hosts.

Near/far: the scene's bounds (sphere, or the sphere around a box) enlarged by
`bounds_margin`; rays run from where that sphere starts (at least `min_near`)
to where it ends, measured along the ray from its distance to the centre
(|o - c| -/+ r: the same interval for every ray of a camera, so rays that miss
the sphere still get a valid, empty interval). Without a bounded box the far
plane moves out to |o - c| + r * `unbounded_far_factor` for scene contraction.

Empty-space skipping (`hull_resolution` > 0, bounded scenes with masks): the
visual hull of the training masks (nerfcast.hull) narrows every ray's interval
to the occupied voxels, train, test and turntable rays alike; training batches
are drawn from the rays that meet the hull only (the others render the known
background exactly and have nothing to learn). The hull is carved (and grown by a
voxel for marching) once per SceneData; given `hull_cache` (a run's `hull.npz`) it
is read from there when the file's key matches the masks, cameras, box and
settings, and `save_hull_cache()` writes a freshly carved one there.

Hull normals (`set_hull_normals(True)`, for a model with `hull_normal_prior`): every
ray that meets the hull also carries `hull_normals` [..., 3], the outward normal of
the smoothed hull where it enters (nerfcast.hull.hull_normals): the soft hull of the
masks' coverage (`soft_hull_normals`), or the carved hull where a ray misses the soft
one; zero for the rays that meet no hull.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import gin
import numpy as np

from eval import cameras
from eval import scene as scene_lib
from eval.errors import InputError
from nerfcast import hull as hull_lib

log = logging.getLogger(__name__)

RAY_KEYS = ("origins", "directions", "radii", "image_ids", "near", "far")


@gin.configurable
@dataclasses.dataclass(frozen=True)
class DataConfig:
  image_set: str | None = None      # None: frames' own images; else an extra_images set name
  color_space: str = "srgb"         # the space the field is fit in (and metrics are taken in)
  background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # known background where masks exist
  bounds_margin: float = 1.1
  min_near: float = 0.02
  unbounded_far_factor: float = 10.0
  # Visual-hull voxels per box side for empty-space skipping (0: off). 64 at
  # 64 px images: a voxel about a pixel's footprint at the object.
  hull_resolution: int = 64
  hull_margin_px: float = 1.0
  # Hull normals (a model with hull_normal_prior) from the soft hull of the masks' coverage
  # (nerfcast.hull.soft_hull), blurred by `soft_hull_sigma` voxels, where a ray crosses its 1/2
  # level; the carved hull's (blurred by 1.5 voxels) for the rest and with soft_hull_normals off.
  # On mirror_demo's test views (64 views, 64^3): 2.0 degrees median error against datagen's normal
  # AOV (mean 5.8) where the carved hull has 8.4 (mean 12.5); full's test PSNR per step +0.7 dB at
  # 1300 steps (docs/nerfcast.md, "Normals from the soft hull").
  soft_hull_normals: bool = True
  soft_hull_sigma: float = 1.0
  seed: int = 0

  def __post_init__(self):
    if self.color_space not in ("srgb", "linear"):
      raise ValueError(f"DataConfig.color_space must be 'srgb' or 'linear', got {self.color_space!r}")
    if len(self.background) != 3:
      raise ValueError(f"DataConfig.background must be an RGB triple, got {self.background!r}")


def bounding_sphere(scene: scene_lib.Scene) -> tuple[np.ndarray, float]:
  """Centre [3] and radius of the sphere enclosing the scene's bounds."""
  b = scene.bounds
  if b.type == "box":
    lo, hi = b.box()
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo) / 2.0)
  return np.asarray(b.center, np.float64), float(b.radius)


def near_far(origins: np.ndarray, center: np.ndarray, radius: float, config: DataConfig,
             bounded: bool) -> tuple[np.ndarray, np.ndarray]:
  """Per-ray near/far [..., 1] from the origin's distance to the bounding sphere."""
  dist = np.linalg.norm(origins - center, axis=-1, keepdims=True)
  r = radius * config.bounds_margin
  near = np.maximum(dist - r, config.min_near)
  far = dist + (r if bounded else radius * config.unbounded_far_factor)
  return near.astype(np.float32), np.maximum(far, near + 1e-3).astype(np.float32)


def camera_rays(intrinsics: np.ndarray, camera_to_world: np.ndarray, height: int, width: int,
                image_ids, center, radius, config: DataConfig, bounded: bool) -> dict:
  """Ray dict [N, H, W, ...] for N cameras, in the model's input format."""
  rays = cameras.pixel_rays(intrinsics, camera_to_world, height, width)
  near, far = near_far(rays["origins"], center, radius, config, bounded)
  ids = np.broadcast_to(np.asarray(image_ids, np.int32).reshape(-1, 1, 1), near.shape[:-1])
  return {**rays, "near": near, "far": far, "image_ids": np.ascontiguousarray(ids)}


@dataclasses.dataclass
class SplitRays:
  """One split's images and rays, per image [N, H, W, ...]."""
  names: list[str]
  rays: dict
  rgb: np.ndarray
  mask: np.ndarray | None

  @property
  def shape(self) -> tuple[int, int, int]:
    return self.rgb.shape[:3]


def _check_trainable(scene: scene_lib.Scene, train: scene_lib.SplitData) -> None:
  """Refuses training sets a field cannot be fit to (they would train silently to nothing)."""
  if len(train.names) < 2:
    raise InputError(scene.root / scene_lib.SCENE_FILE,
                     f"{len(train.names)} training view: a radiance field needs at least 2 views")
  if train.masks is not None:
    for name, mask in zip(train.names, train.masks):
      if not np.any(mask > 0):
        frame = next(f for f in scene.frames_in("train") if f.name == name)
        where = scene.path(frame.mask) if frame.mask and frame.mask != "alpha" else scene.path(frame.image)
        raise InputError(where, f"mask of training frame {name!r} is all zero (no object pixels)")


def _subset_split(scene, split: scene_lib.SplitData, views) -> scene_lib.SplitData:
  """The split's frames `views` (indices, the reference among them), in that order."""
  views = [int(v) for v in views]
  where = scene.root / scene_lib.SCENE_FILE
  if not views or len(set(views)) != len(views) or not all(0 <= v < len(split.names) for v in views):
    raise InputError(where, f"train_views {views}: distinct indices of the {len(split.names)} training frames asked for")
  if split.reference_index not in views:
    raise InputError(where, f"train_views {views} leave out the reference frame {split.reference_index}")
  pick = lambda x: None if x is None else x[views]
  return dataclasses.replace(split, names=[split.names[v] for v in views], images=split.images[views],
                             masks=pick(split.masks), camera_to_world=split.camera_to_world[views],
                             intrinsics=split.intrinsics[views],
                             illumination_ids=[split.illumination_ids[v] for v in views],
                             reference_index=views.index(split.reference_index),
                             paths=[split.paths[v] for v in views])


class SceneData:
  """Train and test rays of a scene; see the module docstring."""

  def __init__(self, scene_dir, config: DataConfig | None = None, *, bounded: bool | None = None,
               load_test: bool = True, hull_cache=None, train_views=None):
    """train_views: indices of the training frames to keep (the reference among them), or None
    for all; the hull, the rays and the images are those views' only."""
    self.config = config or DataConfig()
    self.hull_cache = Path(hull_cache) if hull_cache is not None else None
    self._hull_grids = None  # (occupancy, grown), made once
    self._soft_hull_grid = None  # the soft hull, made once where hull normals need it
    self._hull_unsaved = False
    self.hull_carved = False  # whether this load carved the hull (False: none, or read from the cache)
    self.with_hull_normals = False  # whether rays carry `hull_normals` (set_hull_normals)
    self.scene = scene_lib.load_scene(scene_dir)
    self.center, self.radius = bounding_sphere(self.scene)
    train = scene_lib.load_split(self.scene, "train", image_set=self.config.image_set,
                                 color_space=self.config.color_space, background=self.config.background)
    if train_views is not None:
      train = _subset_split(self.scene, train, train_views)
    _check_trainable(self.scene, train)
    self.has_masks = train.masks is not None
    self.bounded = self.has_masks if bounded is None else bounded
    self.reference_index = train.reference_index
    self.train_split = train
    self.test_split = None
    if load_test and self.scene.frames_in("test"):
      self.test_split = scene_lib.load_split(self.scene, "test", color_space=self.config.color_space,
                                             background=self.config.background)
    self.set_bounded(self.bounded)

  def box(self) -> tuple[np.ndarray, np.ndarray]:
    """The object box: the scene bounds' box enlarged about its centre by `bounds_margin`."""
    lo, hi = self.scene.bounds.box()
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * self.config.bounds_margin
    return mid - half, mid + half

  def set_bounded(self, bounded: bool) -> None:
    """(Re)computes the rays for a bounded box (True) or scene contraction (False)."""
    self.bounded = bool(bounded)
    self.hull, self._hull_grown = None, None
    if self.bounded and self.has_masks and self.config.hull_resolution > 0:
      self.hull, self._hull_grown = self._hull()
    self.train = self._split_rays(self.train_split, np.arange(len(self.train_split.names)))
    self.hull_skip = None
    if self.hull is not None:
      hit = float(np.mean(self.train.rays["far"] > self.train.rays["near"]))
      self.hull_skip = (f"empty space: visual hull of the training masks ({self.config.hull_resolution}^3 voxels, "
                        f"{100 * self.hull.mean():.0f}% of the box occupied); {100 * hit:.0f}% of training rays "
                        f"meet it, only those are sampled and trained")
      log.warning("skip: %s", self.hull_skip)
    self.test = None
    if self.test_split is not None:
      self.test = self._split_rays(self.test_split, np.full(len(self.test_split.names), self.reference_index))

  def _hull(self) -> tuple[np.ndarray, np.ndarray]:
    """(occupancy, occupancy grown by a voxel) of the training masks: from the cache or carved, once."""
    if self._hull_grids is None:
      split, res, margin = self.train_split, self.config.hull_resolution, self.config.hull_margin_px
      self._hull_key = hull_lib.cache_key(split.masks, split.intrinsics, split.camera_to_world, *self.box(),
                                          res, margin)
      occ = hull_lib.read_cache(self.hull_cache, self._hull_key, res) if self.hull_cache else None
      if occ is None:
        occ = hull_lib.carve(split.masks, split.intrinsics, split.camera_to_world, *self.box(),
                             resolution=res, margin_px=margin)
        self.hull_carved = True
        self._hull_unsaved = self.hull_cache is not None
      else:
        log.info("visual hull read from %s", self.hull_cache)
      self._hull_grids = (occ, hull_lib.grow(occ))
    return self._hull_grids

  def save_hull_cache(self) -> None:
    """Writes a hull carved by this load to `hull_cache` (nothing to do otherwise)."""
    if self._hull_unsaved:
      hull_lib.write_cache(self.hull_cache, self._hull_key, self._hull_grids[0])
      self._hull_unsaved = False

  @property
  def num_images(self) -> int:
    return len(self.train.names)

  def _split_rays(self, split: scene_lib.SplitData, image_ids) -> SplitRays:
    rays = camera_rays(split.intrinsics, split.camera_to_world, split.height, split.width, image_ids,
                       self.center, self.radius, self.config, self.bounded)
    return SplitRays(split.names, self.narrow_to_hull(rays), split.images, split.masks)

  def reference_lit_rays(self) -> SplitRays:
    """The training views' rays with the reference's image id: rendered with the reference's
    per-image code, a view shows the object as under the reference's light (relight's prior)."""
    return self._split_rays(self.train_split, np.full(len(self.train_split.names), self.reference_index))

  def narrow_to_hull(self, rays: dict) -> dict:
    """Rays [..., ] with near/far narrowed to the visual hull (unchanged without one)."""
    if self.hull is None:
      return rays
    lead = rays["near"].shape[:-1]
    near, far = hull_lib.hull_intervals(self._hull_grown, *self.box(), rays["origins"].reshape(-1, 3),
                                        rays["directions"].reshape(-1, 3), rays["near"].reshape(-1, 1),
                                        rays["far"].reshape(-1, 1))
    out = {**rays, "near": near.reshape(lead + (1,)), "far": far.reshape(lead + (1,))}
    return self._add_hull_normals(out) if self.with_hull_normals else out

  def _add_hull_normals(self, rays: dict) -> dict:
    """Rays [..., ] already narrowed to the hull, plus their `hull_normals` [..., 3]."""
    return {**rays, "hull_normals": self.hull_entry(rays)[0]}

  def hull_entry(self, rays: dict) -> tuple[np.ndarray, np.ndarray]:
    """(normals [..., 3], depth [...]) of `rays` (narrowed to the hull) where each enters the
    hull: the soft hull's, or the carved one's where a ray misses the soft hull (or with
    soft_hull_normals off). normals: unit outward, zero where the ray enters neither; depth: the
    ray distance to the entry, inf exactly where the normal is zero."""
    if self.hull is None:
      raise ValueError("SceneData.hull_entry: this scene has no visual hull (no masks, or hull_resolution = 0)")
    lead = rays["near"].shape[:-1]
    near, far = rays["near"].reshape(-1, 1), rays["far"].reshape(-1, 1)
    normals = np.zeros((len(near), 3), np.float32)
    depth = np.full(len(near), np.inf)
    rows = np.flatnonzero(far[:, 0] > near[:, 0])
    origins, directions = rays["origins"].reshape(-1, 3), rays["directions"].reshape(-1, 3)
    march = lambda occupancy, r, **kw: hull_lib.hull_normals(occupancy, *self.box(), origins[r], directions[r],
                                                             near[r], far[r], return_depth=True, **kw)
    if self.config.soft_hull_normals:
      soft, soft_depth = march(self._soft_hull(), rows, sigma=self.config.soft_hull_sigma)
      crossed = np.linalg.norm(soft, axis=-1) > 0.5
      normals[rows[crossed]] = soft[crossed]
      depth[rows[crossed]] = soft_depth[crossed]
      log.info("hull normals: %.1f%% of the rays from the soft hull, the rest from the carved one",
               100 * crossed.mean() if len(crossed) else 0.0)
      # A ray that grazes the carved hull may miss the soft one, inside it: the carved hull's normal.
      rows = rows[~crossed]
    carved, carved_depth = march(self.hull, rows)
    normals[rows] = carved
    crossed = np.linalg.norm(carved, axis=-1) > 0.5
    depth[rows[crossed]] = carved_depth[crossed]
    return normals.reshape(lead + (3,)), depth.reshape(lead)

  def _soft_hull(self) -> np.ndarray:
    """The training masks' soft hull (nerfcast.hull.soft_hull) over the carved one: made once."""
    if self._soft_hull_grid is None:
      split = self.train_split
      self._soft_hull_grid = hull_lib.soft_hull(split.masks, split.intrinsics, split.camera_to_world,
                                                *self.box(), self.hull)
    return self._soft_hull_grid

  def set_hull_normals(self, enabled: bool) -> None:
    """Whether rays carry `hull_normals`: the train and test rays gain or lose them in place
    (their hull intervals are kept, not marched again); later ones (turntable_rays) follow."""
    enabled = bool(enabled)
    if enabled and self.hull is None:
      raise ValueError("SceneData.set_hull_normals: this scene has no visual hull (no masks, or hull_resolution = 0)")
    if enabled == self.with_hull_normals:
      return
    self.with_hull_normals = enabled
    for split in (self.train, self.test):
      if split is not None:
        rays = {k: v for k, v in split.rays.items() if k != "hull_normals"}
        split.rays = self._add_hull_normals(rays) if enabled else rays

  def turntable_rays(self, num_frames: int, height: int | None = None, width: int | None = None) -> dict:
    """Rays [F, H, W, ...] of cameras orbiting the bounds centre about world up.

    Distance and elevation are the training cameras' means; intrinsics the
    reference frame's (scaled when another size is asked for).
    """
    up = np.asarray(self.scene.world_up, np.float64)
    up /= np.linalg.norm(up)
    eyes = self.train_split.camera_to_world[:, :3, 3].astype(np.float64) - self.center
    dist = float(np.mean(np.linalg.norm(eyes, axis=-1)))
    elevation = float(np.mean(np.arcsin(np.clip((eyes @ up) / np.linalg.norm(eyes, axis=-1), -1, 1))))
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    h = height or self.train_split.height
    w = width or self.train_split.width
    k = self.train_split.intrinsics[self.reference_index].astype(np.float64).copy()
    k[0] *= w / self.train_split.width
    k[1] *= h / self.train_split.height
    c2ws = []
    for t in np.linspace(0, 2 * np.pi, num_frames, endpoint=False):
      direction = np.cos(elevation) * (np.cos(t) * a + np.sin(t) * b) + np.sin(elevation) * up
      c2ws.append(cameras.look_at(self.center + dist * direction, self.center, up))
    c2ws = np.stack(c2ws)
    return self.narrow_to_hull(camera_rays(np.repeat(k[None], num_frames, 0), c2ws, h, w,
                                           np.full(num_frames, self.reference_index), self.center,
                                           self.radius, self.config, self.bounded))


def flatten(rays: dict) -> dict:
  """[N, H, W, ...] -> [N*H*W, ...] for every leaf."""
  n = int(np.prod(rays["image_ids"].shape))
  return {k: np.ascontiguousarray(v.reshape((n,) + v.shape[len(rays["image_ids"].shape):])) for k, v in rays.items()}


class RayBatches:
  """Deterministic, resumable batches of training rays.

  `batch(step)` is a pure function of (seed, step); the iterator merely keeps
  the next step, which `state()` / `RayBatches(..., state=...)` save and restore.
  Each host gets only its slice of the global batch (`local` positions).
  """

  def __init__(self, data: SceneData, batch_size: int, *, local: slice | None = None,
               state: dict | None = None):
    split = data.train
    flat = flatten(split.rays)
    flat["rgb"] = split.rgb.reshape(-1, 3)
    if split.mask is not None:
      flat["mask"] = split.mask.reshape(-1)
    if data.hull is not None:  # rays outside the hull have nothing to learn
      keep = flat["far"][:, 0] > flat["near"][:, 0]
      flat = {k: np.ascontiguousarray(v[keep]) for k, v in flat.items()}
    self.arrays = flat
    self.num_rays = flat["rgb"].shape[0]
    self.batch_size = int(batch_size)
    self.seed = int(data.config.seed)
    self.local = local or slice(0, self.batch_size)
    self.next_step = 0
    self._perms: dict[int, np.ndarray] = {}
    if state is not None:
      self.restore(state)

  def _perm(self, epoch: int) -> np.ndarray:
    if epoch not in self._perms:
      if len(self._perms) > 2:
        self._perms.pop(min(self._perms))
      self._perms[epoch] = np.random.default_rng([self.seed, epoch]).permutation(self.num_rays)
    return self._perms[epoch]

  def indices(self, step: int) -> np.ndarray:
    """Ray indices of this host's part of global batch `step`."""
    pos = step * self.batch_size + np.arange(self.batch_size)[self.local]
    epochs, offsets = np.divmod(pos, self.num_rays)
    out = np.empty_like(pos)
    for e in np.unique(epochs):
      sel = epochs == e
      out[sel] = self._perm(int(e))[offsets[sel]]
    return out

  def batch(self, step: int) -> dict:
    idx = self.indices(step)
    return {k: v[idx] for k, v in self.arrays.items()}

  def __iter__(self):
    return self

  def __next__(self) -> dict:
    b = self.batch(self.next_step)
    self.next_step += 1
    return b

  def state(self) -> dict:
    return {"seed": self.seed, "next_step": int(self.next_step), "batch_size": self.batch_size,
            "num_rays": int(self.num_rays)}

  def restore(self, state: dict) -> None:
    for key, mine in (("seed", self.seed), ("batch_size", self.batch_size), ("num_rays", self.num_rays)):
      if key in state and int(state[key]) != mine:
        raise InputError("<checkpoint data state>", f"saved {key}={state[key]} but this run has {key}={mine}")
    self.next_step = int(state["next_step"])
