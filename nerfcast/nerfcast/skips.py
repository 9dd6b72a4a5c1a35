"""Leave out what a scene does not need, and log each thing left out.

Skips change defaults only: a model field the gin config binds by name (a variant
file such as full.gin, or a --gin_bindings line) is kept as named, whatever a rule
says, and the declined rule is logged. Every skip that fires is logged as a warning,
returned (nerfcast.train writes it into run_info.json) and shown in sweep reports.

Rules (each one a gin knob of `SkipConfig`, on by default):
* Diffuse scenes skip the secondary cone casting (`cast_reflections=False`), only
  when diffuse is established, never on a guess: a scene whose provenance lists
  its materials (datagen's `asset.parts[].material.kind`) is diffuse when every
  material is "diffuse"; one marked "shiny" never is; otherwise (marked "standard"
  or "unknown", materials not known) the training images are measured, and called
  diffuse only when two measures agree; else cones stay on:
  - highlights: a glossy, metal or mirror object shows highlights far brighter than
    its typical pixel; per training image, the 99.5th percentile of luminance over
    the median within the object mask, in linear colour (the frames' `linear` EXRs
    where they have them), must stay below `diffuse_peak_ratio` in every view.
    Display images with more than `max_clipped_fraction` of saturated pixels cannot
    show a highlight's height: unsure. Under flat light (an overcast sky) a mirror
    or a rough gold sphere reads 1.9-2.4, as low as diffuse objects (1.5-2.2), so
    this alone is no evidence;
  - view dependence: a diffuse surface point looks the same from every view lit
    alike. Points on the visual hull's surface seen by two training views (depths
    agreeing within 1.5 voxels, away from the silhouette) are compared, colour to
    the nearest of the 3x3 pixels around its projection; the share of points whose
    colour changes by more than `view_change_tolerance` (relative) must be below
    `diffuse_view_change_share`. Views lit differently, no hull (no masks) or
    fewer than `min_view_points` compared points: unsure.
  Measured on datagen renders (tests/nerfcast/test_skips_materials.py; spheres
  and a bumpy blob, 32 px, 6 views under one map, 32 spp), the share over 0.1:
  diffuse 0.02 (overcast) to 0.18 (studio light), glossy plastic 0.05-0.23, a
  roughness-1 copper 0.10-0.24, gold of roughness 0.3-0.45 0.17-0.59, mirrors and
  polished aluminium 0.38-0.68; the default 0.03 calls only a flat-lit, cleanly
  rendered diffuse object diffuse. A metal of roughness ~1 is optically near
  diffuse; its datagen provenance (a conductor) keeps its cones.
* Masks turn on the bounded object box (`bounded_box=True`) and the known
  background (the data composites images over `DataConfig.background`).
* Inputs all lit alike (`Scene.lit_alike()`, or a fitted image set that is lit
  like the reference by construction: `relit_gt`, datagen's ground-truth
  relighting) need no per-image embeddings (`appearance="none"`).
* A normal field left to the rules (`NerfCastConfig.normal_field="auto"`, as cpu_small.gin
  has it) is left out (`normal_field=False`) unless the fitted images are lit alike (as the
  rule above decides it, whether or not the variant keeps embeddings): images lit differently,
  or harmonized by relight, disagree, and the image-independent field fitted their
  disagreements, which the per-image codes are there to absorb (make demo, ours: LPIPS 0.080
  without it, 0.097 with it); otherwise, or with the rule off, "auto" becomes True. A model
  without reflections never reads the field: nothing is logged there. True or False is kept.
Only fields the model config has are changed; a rule that would change nothing
is not logged as a skip.
"""
from __future__ import annotations

import dataclasses
import logging

import gin
import numpy as np

log = logging.getLogger(__name__)


@gin.configurable
@dataclasses.dataclass(frozen=True)
class SkipConfig:
  enabled: bool = True
  skip_cone_casting_if_diffuse: bool = True
  measure_diffuse: bool = True
  diffuse_peak_ratio: float = 3.0
  max_clipped_fraction: float = 0.01
  view_change_tolerance: float = 0.1
  diffuse_view_change_share: float = 0.03
  min_view_points: int = 500
  bounded_box_if_masks: bool = True
  no_embeddings_if_lit_alike: bool = True
  no_normal_field_if_lit_differently: bool = True


# extra_images sets rendered under the reference frame's lighting (docs/scene_format.md);
# `relit_perturbed` is not one: its views carry simulated relighting errors on purpose.
LIT_LIKE_REFERENCE_SETS = ("relit_gt",)


def peak_ratio(images: np.ndarray, masks: np.ndarray | None) -> float:
  """99.5th percentile / median of luminance over the (masked) pixels of [N,H,W,3]."""
  lum = images[..., 0] * 0.2126 + images[..., 1] * 0.7152 + images[..., 2] * 0.0722
  values = lum[masks > 0.5] if masks is not None else lum.reshape(-1)
  if values.size == 0:
    return float("inf")
  median = float(np.median(values))
  return float(np.percentile(values, 99.5) / max(median, 1e-6))


def named_fields(config) -> frozenset[str]:
  """Fields of `config` that the parsed gin config binds by name (a variant's choices)."""
  cls = type(config).__name__
  named = set()
  for f in dataclasses.fields(config):
    try:
      gin.query_parameter(f"{cls}.{f.name}")
    except ValueError:  # not bound (or the class not configured at all)
      continue
    named.add(f.name)
  return frozenset(named)


def _replace(config, messages: list[str], named, field: str, value, why: str):
  names = {f.name for f in dataclasses.fields(config)}
  if field not in names or getattr(config, field) == value:
    return config
  if field in named:
    log.info("skip declined: %s stays %r as the config names it (the rule would set %r: %s)",
             field, getattr(config, field), value, why)
    return config
  messages.append(f"{field}={value!r}: {why}")
  return dataclasses.replace(config, **{field: value})


def scene_materials(scene) -> list[str] | None:
  """The material kinds the scene's provenance lists (datagen scenes), or None if unknown."""
  parts = (scene.provenance.get("asset") or {}).get("parts") if isinstance(scene.provenance, dict) else None
  kinds = [(p.get("material") or {}).get("kind") for p in parts or []]
  return kinds if kinds and all(kinds) else None


def _linear_train_images(data) -> tuple[np.ndarray, np.ndarray | None, bool]:
  """(images, masks, hdr): the training frames' own linear EXRs when all have one, else
  their images in linear colour (display-referred: clipped at 1)."""
  from eval import imageio
  from eval import scene as scene_lib
  scene = data.scene
  frames = scene.frames_in("train")
  masks = data.train_split.masks
  if all("linear" in f.aovs for f in frames):
    hdr = np.stack([imageio.read_image(scene.root / f.aovs["linear"])[..., :3] for f in frames])
    if masks is None or hdr.shape[:3] == masks.shape:
      return hdr, masks, True
  split = scene_lib.load_split(scene, "train", color_space="linear")
  return split.images, split.masks, False


def _erode(mask: np.ndarray) -> np.ndarray:
  """[H, W] bool minus its boundary pixels (3x3)."""
  h, w = mask.shape
  padded = np.pad(mask, 1)
  out = np.ones_like(mask)
  for dy in range(3):
    for dx in range(3):
      out &= padded[dy:dy + h, dx:dx + w]
  return out


def view_changes(data, images: np.ndarray, masks: np.ndarray) -> np.ndarray:
  """Relative colour change [P] of hull-surface points between pairs of training views.

  Each view's object pixels (the mask eroded by a pixel) give a point on the visual
  hull's surface (the ray's entry into the hull, data.train rays narrowed to it);
  in every other view where that point is in front (its distance agrees with that
  view's own hull depth there within 1.5 voxels) it is compared with the 3x3 pixels
  around its projection: |a - b|_1 / mean(|a|_1, |b|_1), the smallest of the nine.
  """
  from eval import cameras
  lo, hi = data.box()
  voxel = float(np.max((hi - lo) / data.hull.shape[0]))
  rays, split = data.train.rays, data.train_split
  near, far = rays["near"][..., 0].astype(np.float64), rays["far"][..., 0]
  # near is a march step (half a voxel) before the hull grown by one voxel.
  depth = near + 1.5 * voxel
  inner = np.stack([_erode(m > 0.5) for m in masks]) & (far > near)
  n, h, w = inner.shape
  images = np.asarray(images, np.float64)
  out = [np.zeros(0)]
  for i in range(n):
    points = rays["origins"][i][inner[i]] + depth[i][inner[i]][:, None] * rays["directions"][i][inner[i]]
    colour = images[i][inner[i]]
    for j in range(n):
      if j == i:
        continue
      xy, z = cameras.project_points(split.intrinsics[j], split.camera_to_world[j], points)
      col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
      ok = (z > 0) & (col >= 1) & (col < w - 1) & (row >= 1) & (row < h - 1)
      dist = np.linalg.norm(points - split.camera_to_world[j][:3, 3], axis=-1)
      ok[ok] &= inner[j][row[ok], col[ok]]
      ok[ok] &= np.abs(dist[ok] - depth[j][row[ok], col[ok]]) < 1.5 * voxel
      a, best = colour[ok], np.full(int(ok.sum()), np.inf)
      for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
          b = images[j][row[ok] + dy, col[ok] + dx]
          best = np.minimum(best, 2 * np.abs(a - b).sum(-1) / np.maximum(a.sum(-1) + b.sum(-1), 1e-6))
      out.append(best)
  return np.concatenate(out)


def measure_diffuse(images, masks, hdr: bool, skip_config: SkipConfig, data=None,
                    lit_alike: bool = False) -> tuple[str, str]:
  """("diffuse" | "not shown diffuse" | "unsure", why): the peak ratios, then the view changes.

  data (a SceneData with a hull) and lit_alike (the measured images share one lighting)
  are needed for the view test; without them the answer is at best "unsure".
  """
  if not hdr:
    lum_max = np.max(images, axis=-1)
    inside = lum_max[masks > 0.5] if masks is not None else lum_max.reshape(-1)
    clipped = float(np.mean(inside >= 0.99)) if inside.size else 1.0
    if clipped > skip_config.max_clipped_fraction:
      return "unsure", f"{clipped:.1%} of the object's pixels are saturated: highlights cannot be measured"
  ratios = [peak_ratio(images[k:k + 1], None if masks is None else masks[k:k + 1]) for k in range(len(images))]
  ratio = max(ratios) if ratios else float("inf")
  what = f"largest peak/median luminance over the views {ratio:.2f}{' (HDR)' if hdr else ''}"
  if ratio >= skip_config.diffuse_peak_ratio:
    return "not shown diffuse", f"{what} >= {skip_config.diffuse_peak_ratio}"
  what += f" < {skip_config.diffuse_peak_ratio}"
  if not lit_alike:
    return "unsure", f"{what}, but the views are lit differently: view dependence cannot be measured"
  if data is None or data.hull is None or masks is None:
    return "unsure", f"{what}, but without masks (a visual hull) view dependence cannot be measured"
  changes = view_changes(data, images, masks)
  if changes.size < skip_config.min_view_points:
    return "unsure", (f"{what}, but only {changes.size} surface points are seen by two views "
                      f"(< {skip_config.min_view_points}): view dependence not measured")
  share = float(np.mean(changes > skip_config.view_change_tolerance))
  what += (f"; {share:.3f} of {changes.size} surface points change colour by more than "
           f"{skip_config.view_change_tolerance:.0%} between views")
  if share >= skip_config.diffuse_view_change_share:
    return "not shown diffuse", f"{what} (>= {skip_config.diffuse_view_change_share})"
  return "diffuse", f"{what} (< {skip_config.diffuse_view_change_share})"


def diffuse_verdict(data, skip_config: SkipConfig) -> tuple[str, str]:
  """("diffuse" | "not diffuse" | "unsure", why): the evidence for dropping cone casting."""
  scene = data.scene
  kinds = scene_materials(scene)
  if kinds is not None:
    if all(k == "diffuse" for k in kinds):
      return "diffuse", f"every material of the scene's asset is diffuse ({sorted(set(kinds))})"
    return "not diffuse", f"the scene's asset has non-diffuse materials ({sorted(set(kinds))})"
  if scene.material_class == "shiny":
    return "not diffuse", "scene is marked material_class='shiny'"
  if not skip_config.measure_diffuse:
    if scene.material_class == "standard":
      return "diffuse", "scene is marked material_class='standard' (not measured)"
    return "unsure", "materials unknown and measure_diffuse is off"
  # The measured images are the frames' own (not an image set): lit alike when the frames are.
  verdict, why = measure_diffuse(*_linear_train_images(data), skip_config, data=data,
                                 lit_alike=scene.lit_alike())
  return verdict, f"scene marked {scene.material_class!r}, materials unknown, measured: {why}"


def _resolve_normal_field(model_config, messages: list[str], skip_config: SkipConfig, lit_alike: str | None):
  """normal_field "auto" -> False for training images not shown lit alike (rule on), else True."""
  if getattr(model_config, "normal_field", None) != "auto":
    return model_config
  if skip_config.enabled and skip_config.no_normal_field_if_lit_differently and not lit_alike:
    if model_config.reflections:
      messages.append("normal_field=False: training images not lit alike (lit differently, or harmonized by "
                      "relight): no normal field")
    return dataclasses.replace(model_config, normal_field=False)
  return dataclasses.replace(model_config, normal_field=True)


def apply_skips(model_config, data, skip_config: SkipConfig | None = None):
  """Returns (model_config with skips applied, list of logged skip messages).

  data: a nerfcast.data.SceneData (its scene, training images and masks). Fields the
  parsed gin config binds by name are never changed (see the module doc).
  """
  skip_config = skip_config or SkipConfig()
  messages: list[str] = []
  if not skip_config.enabled:
    return _resolve_normal_field(model_config, messages, skip_config, None), messages
  scene = data.scene
  named = named_fields(model_config)
  if skip_config.skip_cone_casting_if_diffuse and getattr(model_config, "cast_reflections", False):
    verdict, why = diffuse_verdict(data, skip_config)
    if verdict == "diffuse":
      model_config = _replace(model_config, messages, named, "cast_reflections", False,
                              f"scene is diffuse ({why}): no cone casting")
    else:
      log.info("cone casting kept: %s (%s)", verdict, why)
  if skip_config.bounded_box_if_masks and data.has_masks:
    model_config = _replace(model_config, messages, named, "bounded_box", True,
                            "training frames have masks: bounded object box and known background "
                            "instead of scene contraction")
  # A scene harmonized by relight carries the reference's illumination id on every
  # frame, but its images are lit alike only approximately: that residual is what
  # the shading embedding exists to absorb, so it is kept.
  harmonized = "relight" in scene.provenance
  if harmonized:
    log.info("scene was harmonized by relight: per-image embeddings kept despite one illumination id")
  image_set = data.config.image_set
  lit_alike = None  # why the fitted images are lit alike, if they are
  if image_set in LIT_LIKE_REFERENCE_SETS:
    lit_alike = f"training image set {image_set!r} is lit like the reference by construction"
  elif scene.lit_alike() and not harmonized:
    lit_alike = f"all training frames share illumination {scene.illumination_ids()[0]!r}"
  if skip_config.no_embeddings_if_lit_alike and lit_alike:
    model_config = _replace(model_config, messages, named, "appearance", "none", f"{lit_alike}: no per-image embeddings")
  model_config = _resolve_normal_field(model_config, messages, skip_config, lit_alike)
  for m in messages:
    log.warning("skip: %s", m)
  return model_config, messages
