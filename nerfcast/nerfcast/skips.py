"""Leave out what a scene does not need, and log each thing left out.

Rules (each one a gin knob of `SkipConfig`, on by default):
* Diffuse scenes skip the secondary cone casting (`cast_reflections=False`):
  a scene marked `material_class == "standard"`, or an "unknown" one measured
  as diffuse. The measurement is a heuristic on the training images, chosen
  here because the paper leaves it open: a glossy or mirror object shows
  highlights and reflected detail far brighter than its typical pixel, so we
  take the ratio of the 99.5th percentile of luminance to the median within the
  object mask (the whole image without masks); below `diffuse_peak_ratio` the
  scene counts as diffuse. A "shiny" scene is never measured.
* Masks turn on the bounded object box (`bounded_box=True`) and the known
  background (the data composites images over `DataConfig.background`).
* Inputs all lit alike (`Scene.lit_alike()`, or a fitted image set that is lit
  like the reference by construction: `relit_gt`, datagen's ground-truth
  relighting) need no per-image embeddings (`appearance="none"`).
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
  bounded_box_if_masks: bool = True
  no_embeddings_if_lit_alike: bool = True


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


def _replace(config, messages: list[str], field: str, value, why: str):
  names = {f.name for f in dataclasses.fields(config)}
  if field not in names or getattr(config, field) == value:
    return config
  messages.append(f"{field}={value!r}: {why}")
  return dataclasses.replace(config, **{field: value})


def apply_skips(model_config, data, skip_config: SkipConfig | None = None):
  """Returns (model_config with skips applied, list of logged skip messages).

  data: a nerfcast.data.SceneData (its scene, training images and masks).
  """
  skip_config = skip_config or SkipConfig()
  messages: list[str] = []
  if not skip_config.enabled:
    return model_config, messages
  scene = data.scene
  if skip_config.skip_cone_casting_if_diffuse:
    if scene.material_class == "standard":
      model_config = _replace(model_config, messages, "cast_reflections", False,
                              "scene is marked material_class='standard' (diffuse): no cone casting")
    elif scene.material_class == "unknown" and skip_config.measure_diffuse:
      ratio = peak_ratio(data.train_split.images, data.train_split.masks)
      if ratio < skip_config.diffuse_peak_ratio:
        model_config = _replace(model_config, messages, "cast_reflections", False,
                                f"scene measured as diffuse (peak/median luminance {ratio:.2f} < "
                                f"{skip_config.diffuse_peak_ratio}): no cone casting")
      else:
        log.info("scene measured as shiny (peak/median luminance %.2f): cone casting kept", ratio)
  if skip_config.bounded_box_if_masks and data.has_masks:
    model_config = _replace(model_config, messages, "bounded_box", True,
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
    model_config = _replace(model_config, messages, "appearance", "none", f"{lit_alike}: no per-image embeddings")
  for m in messages:
    log.warning("skip: %s", m)
  return model_config, messages
