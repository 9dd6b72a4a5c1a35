"""Deterministic, checkpointable training batches from datagen training sets.

A dataset is a folder with `manifest.json` ({"format": "mvrelight-dataset",
"scenes": [{"path": "scenes/<id>", ...}]}) or a plain list of scene folders.
Each scene is a scene folder (eval.scene) whose training frames are lit
differently and whose `relit_gt` extra images are the same views under the
reference frame's illumination (the denoiser's targets).

Sample order. Global sample g (g = 0, 1, ...) is sample `position` of `epoch`
(epoch = g // S, position = g % S, S scenes): the scene at that position of a
permutation drawn from (seed, epoch), with N views drawn from
(seed, epoch, position): the reference first, then N - 1 other training views
(without replacement while the scene has enough). So a batch is a pure
function of (seed, epoch, position): the iterator state is just those three
numbers, it round-trips through a checkpoint, and it does not depend on how
many hosts read the data.

Host sharding. A global batch is samples [g, g + B); process p of P loads only
rows [p B / P, (p + 1) B / P) of it (its own scenes) and `mesh.global_batch`
assembles the global arrays with `jax.make_array_from_process_local_data`.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from eval.errors import InputError
from eval.scene import load_scene, load_split

MANIFEST = "manifest.json"
DATASET_FORMAT = "mvrelight-dataset"


def dataset_scene_paths(root) -> list[Path]:
  """Scene folders of a dataset folder (manifest.json) or of one scene folder."""
  root = Path(root)
  manifest = root / MANIFEST
  if manifest.exists():
    try:
      data = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError) as e:
      raise InputError(manifest, f"cannot parse dataset manifest ({e})") from None
    if data.get("format") != DATASET_FORMAT:
      raise InputError(manifest, f"not a dataset manifest: 'format' must be {DATASET_FORMAT!r}")
    scenes = data.get("scenes")
    if not isinstance(scenes, list) or not scenes:
      raise InputError(manifest, "'scenes' must be a non-empty list")
    try:
      return [root / s["path"] for s in scenes]
    except (KeyError, TypeError):
      raise InputError(manifest, "every entry of 'scenes' needs a 'path'") from None
  if (root / "scene.json").exists():
    return [root]
  raise InputError(root, f"neither a dataset ({MANIFEST}) nor a scene folder (scene.json)")


def check_scenes(scene_paths) -> None:
  """Reads every scene's scene.json (not its images) before a run writes anything: a malformed
  one, or one with fewer than 2 training views (no view to relight beside the reference),
  raises InputError naming it."""
  for path in scene_paths:
    scene = load_scene(path, check_files=False)
    views = len(scene.frames_in("train"))
    if views < 2:
      raise InputError(Path(path) / "scene.json", f"has {views} training view(s); relighting needs at least 2 "
                                                  "(the reference and a view to relight)")


def box_downsample(images: np.ndarray, size: int) -> np.ndarray:
  """[N, H, W, C] -> [N, size, size, C] by averaging factor x factor blocks."""
  n, h, w, c = images.shape
  if h == size and w == size:
    return images
  if h != w or h % size:
    raise ValueError(f"images of {w}x{h} cannot be box-downsampled to {size}x{size}")
  f = h // size
  return images.reshape(n, size, f, size, f, c).mean(axis=(2, 4))


def scale_intrinsics(intrinsics: np.ndarray, factor: float) -> np.ndarray:
  """Intrinsics for the image resized by `factor` (pixel corners at integers)."""
  k = np.array(intrinsics, np.float32, copy=True)
  k[..., :2, :] *= factor
  return k


@dataclasses.dataclass
class SceneArrays:
  """One training scene at the training resolution; images in [-1, 1]."""
  inputs: np.ndarray          # [V, S, S, 3]
  targets: np.ndarray         # [V, S, S, 3]
  camera_to_world: np.ndarray  # [V, 4, 4]
  intrinsics: np.ndarray      # [V, 3, 3]
  reference_index: int
  masks: np.ndarray = None    # [V, S, S] foreground coverage in [0, 1] (ones without masks)
  lookup: np.ndarray = None   # [V, S, S, 3] the reference lookup's conditioning images (relight.lookup;
                              # [V, S, S, 12] with its context parts, lookup.CONTEXT_PARTS)


def load_scene_arrays(path, image_size: int, target_set: str = "relit_gt", *, reference_lookup: bool = False,
                      lookup_cache=None, lookup_context: bool = False) -> SceneArrays:
  """A scene's training views at `image_size`; with `reference_lookup`, also their reference
  lookup (relight.lookup.scene_lookup, kept in `lookup_cache` when given; with its context
  parts where `lookup_context`)."""
  scene = load_scene(path, check_files=False)
  inputs = load_split(scene, "train", color_space="srgb")
  targets = load_split(scene, "train", image_set=target_set, color_space="srgb")
  factor = image_size / inputs.width

  def to_unit(images):
    try:
      small = box_downsample(images, image_size)
    except ValueError as e:  # e.g. a training set rendered smaller than the trainer's image_size
      raise InputError(scene.root, f"{e}: render the training set at {image_size} px or a multiple "
                                   "(datagen SceneConfig.resolution), or lower train.image_size") from None
    return np.clip(small, 0.0, 1.0) * 2.0 - 1.0

  masks = np.ones(inputs.images.shape[:3], np.float32) if inputs.masks is None else inputs.masks
  arrays = SceneArrays(
      inputs=to_unit(inputs.images).astype(np.float32),
      targets=to_unit(targets.images).astype(np.float32),
      camera_to_world=inputs.camera_to_world.astype(np.float32),
      intrinsics=scale_intrinsics(inputs.intrinsics, factor),
      reference_index=int(inputs.reference_index),
      masks=box_downsample(masks[..., None].astype(np.float32), image_size)[..., 0])
  if reference_lookup:
    from relight import lookup as lookup_lib
    arrays.lookup = lookup_lib.scene_lookup(scene.root, arrays.inputs, arrays.masks, arrays.reference_index,
                                            cache_dir=lookup_cache, context=lookup_context)
  return arrays


def color_transferred(inputs: np.ndarray, masks: np.ndarray, reference: int) -> np.ndarray:
  """inputs [V, S, S, 3] in [-1, 1] with each view's foreground matched to the reference's
  per-channel mean and std (relight.baselines.color_transfer): the CPU-scale model's
  conditioning images, so the network learns the shading, not the global colour."""
  from relight import baselines
  unit = np.clip((inputs + 1.0) / 2.0, 0.0, 1.0)
  return (baselines.color_transfer(unit, masks, reference) * 2.0 - 1.0).astype(np.float32)


def choose_views(num_views: int, reference: int, frames: int, rng: np.random.Generator) -> np.ndarray:
  """`frames` view indices of a scene with `num_views` views, reference first."""
  others = np.array([v for v in range(num_views) if v != reference], np.int64)
  need = frames - 1
  if need <= 0:
    return np.array([reference])
  if len(others) == 0:
    pick = np.full(need, reference)
  else:
    pick = rng.choice(others, size=need, replace=need > len(others))
  return np.concatenate([[reference], pick]).astype(np.int64)


class SceneBatchIterator:
  """Batches {inputs, targets [B_local, N, S, S, 3], camera_to_world [.., 4, 4],
  intrinsics [.., 3, 3]} for this process; views[:, 0] is each scene's reference.

  State: {"epoch", "position", "seed"} (see module doc); `frames` (N) is set
  per curriculum stage with `set_frames`.
  """

  def __init__(self, scene_paths, *, global_batch: int, frames: int, image_size: int,
               seed: int = 0, target_set: str = "relit_gt", process_index: int = 0,
               process_count: int = 1, cache_size: int = 256, color_transfer: bool = False,
               reference_lookup: bool = False, lookup_cache=None, lookup_context: bool = False):
    self.scene_paths = [Path(p) for p in scene_paths]
    if not self.scene_paths:
      raise ValueError("a training dataset needs at least one scene")
    if global_batch % process_count:
      raise ValueError(f"global batch {global_batch} is not divisible by {process_count} processes")
    self.global_batch = int(global_batch)
    self.local_batch = self.global_batch // process_count
    self.process_index = int(process_index)
    self.frames = int(frames)
    self.image_size = int(image_size)
    self.target_set = target_set
    self.seed = int(seed)
    self.epoch = 0
    self.position = 0
    self._cache: dict[int, SceneArrays] = {}
    self._cache_size = cache_size
    self.color_transfer = bool(color_transfer)
    # Conditioning images from the reference lookup (relight.lookup: colour transfer, then the
    # reference's colours read through the hull), a function of the whole scene and its reference,
    # so made once per scene (and kept on disk in `lookup_cache` across epochs and restarts).
    self.reference_lookup = bool(reference_lookup)
    self.lookup_cache = lookup_cache
    self.lookup_context = bool(lookup_context)  # inputs [N, S, S, 12]: lookup.CONTEXT_PARTS

  # -- state
  def state(self) -> dict:
    return {"epoch": int(self.epoch), "position": int(self.position), "seed": int(self.seed)}

  def restore(self, state: dict) -> None:
    self.epoch, self.position, self.seed = int(state["epoch"]), int(state["position"]), int(state["seed"])

  def set_frames(self, frames: int) -> None:
    self.frames = int(frames)

  # -- sampling
  def _permutation(self, epoch: int) -> np.ndarray:
    return np.random.default_rng([self.seed, epoch]).permutation(len(self.scene_paths))

  def _scene(self, index: int) -> SceneArrays:
    if index not in self._cache:
      if len(self._cache) >= self._cache_size:
        self._cache.pop(next(iter(self._cache)))
      self._cache[index] = load_scene_arrays(self.scene_paths[index], self.image_size, self.target_set,
                                             reference_lookup=self.reference_lookup,
                                             lookup_cache=self.lookup_cache, lookup_context=self.lookup_context)
    return self._cache[index]

  def sample(self, epoch: int, position: int) -> dict:
    """One scene sample: arrays [N, ...] (global sample `position` of `epoch`)."""
    scene_index = int(self._permutation(epoch)[position])
    arrays = self._scene(scene_index)
    rng = np.random.default_rng([self.seed, epoch, position, 1])
    views = choose_views(len(arrays.inputs), arrays.reference_index, self.frames, rng)
    inputs = arrays.inputs[views]
    if self.reference_lookup:  # every view against the scene's reference, views[0]
      inputs = arrays.lookup[views]
    elif self.color_transfer:  # views[0] is the reference
      inputs = color_transferred(inputs, arrays.masks[views], 0)
    return {"inputs": inputs, "targets": arrays.targets[views],
            "camera_to_world": arrays.camera_to_world[views], "intrinsics": arrays.intrinsics[views]}

  def _advance(self, epoch: int, position: int) -> tuple[int, int]:
    position += 1
    if position == len(self.scene_paths):
      return epoch + 1, 0
    return epoch, position

  def next_local(self) -> dict:
    """This process's rows of the next global batch; advances the state by one batch."""
    epoch, position = self.epoch, self.position
    rows = []
    first, last = self.process_index * self.local_batch, (self.process_index + 1) * self.local_batch
    for g in range(self.global_batch):
      if first <= g < last:
        rows.append(self.sample(epoch, position))
      epoch, position = self._advance(epoch, position)
    self.epoch, self.position = epoch, position
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
