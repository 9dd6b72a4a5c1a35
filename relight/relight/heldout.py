"""A held-out relighting set and its scores: what the model must beat, measured.

Scenes are datagen scenes with `relit_gt` (a dataset folder or scene folders,
e.g. gin_configs/datagen/heldout_relight.gin's). A group is a scene's reference
plus its next `frames - 1` training views; the score of a relit group is over
its non-reference views (the reference is an input, not a result) against
`relit_gt`, PSNR on images in [0, 1], next to the two trivial baselines
(relight.baselines): identity and colour transfer to the reference.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from eval import metrics
from eval.scene import load_scene
from relight import baselines
from relight import data as data_lib


@dataclasses.dataclass
class HeldoutGroups:
  """B groups of N views at the model's resolution; images in [-1, 1]."""
  inputs: np.ndarray           # [B, N, S, S, 3]
  targets: np.ndarray          # [B, N, S, S, 3]
  masks: np.ndarray            # [B, N, S, S]
  camera_to_world: np.ndarray  # [B, N, 4, 4]
  intrinsics: np.ndarray       # [B, N, 3, 3]
  names: list                  # scene names
  material_classes: list
  lookup: np.ndarray = None    # [B, N, S, S, 3] the reference lookup's conditioning images (relight.lookup;
                               # 12 channels with its context parts)


def load_groups(dataset, *, frames: int, image_size: int, max_scenes: int | None = None,
                reference_lookup: bool = False, lookup_cache=None, lookup_context: bool = False) -> HeldoutGroups:
  """The first group (reference + next frames - 1 views) of each held-out scene; with
  `reference_lookup`, also their reference lookup on the hull of the group's own masks
  (relight.lookup.scene_lookup's views: the group is all the model is given)."""
  paths = [p for d in (dataset if isinstance(dataset, (list, tuple)) else [dataset])
           for p in data_lib.dataset_scene_paths(d)][:max_scenes]
  keys = ("inputs", "targets", "masks", "camera_to_world", "intrinsics")
  rows = {k: [] for k in keys + (("lookup",) if reference_lookup else ())}
  names, classes = [], []
  for path in paths:
    arrays = data_lib.load_scene_arrays(path, image_size)
    scene = load_scene(path, check_files=False)
    others = [v for v in range(len(arrays.inputs)) if v != arrays.reference_index]
    views = [arrays.reference_index] + others[:frames - 1]
    if len(views) < frames:
      raise ValueError(f"{path}: {len(views)} training views, a group of {frames} needs more")
    for k in keys:
      rows[k].append(getattr(arrays, k)[views])
    if reference_lookup:
      from relight import lookup as lookup_lib
      rows["lookup"].append(lookup_lib.scene_lookup(path, arrays.inputs[views], arrays.masks[views],
                                                    arrays.reference_index, cache_dir=lookup_cache, views=views,
                                                    context=lookup_context))
    names.append(scene.root.name)
    classes.append(scene.material_class)
  return HeldoutGroups(**{k: np.stack(v) for k, v in rows.items()}, names=names, material_classes=classes)


def to_unit(x):
  return np.clip((np.asarray(x, np.float64) + 1.0) / 2.0, 0.0, 1.0)


def group_psnr(relit, groups: HeldoutGroups) -> np.ndarray:
  """Mean PSNR per group [B] of the non-reference views of relit [B, N, S, S, 3] in [-1, 1]."""
  pred, gt = to_unit(relit)[:, 1:], to_unit(groups.targets)[:, 1:]
  b, n = pred.shape[:2]
  per_view = np.asarray(metrics.psnr(pred.reshape((b * n,) + pred.shape[2:]),
                                     gt.reshape((b * n,) + gt.shape[2:])))
  return per_view.reshape(b, n).mean(axis=1)


def baseline_images(groups: HeldoutGroups) -> dict:
  """{"identity", "color transfer"} (and "reference lookup" where the groups carry it)
  -> [B, N, S, S, 3] in [-1, 1]."""
  transfer = np.stack([baselines.color_transfer(to_unit(x), m, 0) for x, m in
                       zip(groups.inputs, groups.masks)]) * 2.0 - 1.0
  out = {"identity": groups.inputs, "color transfer": transfer}
  if groups.lookup is not None:
    out["reference lookup"] = groups.lookup[..., :3]
  return out
