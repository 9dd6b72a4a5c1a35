"""Scene and dataset configurations (gin-configurable dataclasses).

gin files bind e.g. `SceneConfig.num_train = 64`; `from_gin` parses a file
(plus bindings) into a SceneConfig/DatasetConfig without leaving gin state behind.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import gin

LIGHT_KINDS = ("studio", "overcast", "low_key", "sunsky")


@gin.configurable
@dataclasses.dataclass
class SceneConfig:
  """One multi-illumination scene.

  asset: "procedural[:<index>[:<shape>]]", "sphere", "mirror_sphere" or a mesh path.
  mirror: render the asset's perfect-mirror copy.
  lights: map sources drawn per training frame: procedural kinds (LIGHT_KINDS)
    and/or paths of user EXR/HDR maps or folders of them.
  reference_light: optional fixed source for the reference (first) training frame.
  extra_sets: any of "relit_gt", "relit_perturbed".
  """
  name: str = "scene"
  asset: str = "procedural"
  asset_seed: int | None = None
  mirror: bool = False
  num_train: int = 16
  num_test: int = 8
  resolution: int = 64
  spp: int = 16
  max_depth: int = 8
  camera_distance: float = 3.0
  fill: float = 0.9
  hemisphere: bool = True
  lights: tuple = ("studio", "overcast", "low_key", "sunsky")
  reference_light: str | None = None
  single_light: bool = False  # every frame under the reference map (e.g. the mirror sphere)
  env_height: int = 64
  augment: bool = True
  exposure_sigma: float = 0.5
  white_balance_sigma: float = 0.1
  sun_to_sky: float | None = None
  extra_sets: tuple = ("relit_gt",)
  perturb_amplitude_deg: float = 5.0
  perturb_frequency: float = 1.5
  png_bits: int = 8
  variant: str | None = None

  def __post_init__(self):
    self.lights = tuple(self.lights)
    self.extra_sets = tuple(self.extra_sets)
    bad = set(self.extra_sets) - {"relit_gt", "relit_perturbed"}
    if bad:
      raise ValueError(f"unknown extra_sets {sorted(bad)}; known: relit_gt, relit_perturbed")
    if self.num_train < 1 or self.num_test < 0 or self.resolution < 1 or self.spp < 1:
      raise ValueError(f"need num_train >= 1, num_test >= 0, resolution >= 1, spp >= 1: {self}")
    if not self.lights:
      raise ValueError("SceneConfig.lights is empty")

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)


@gin.configurable
@dataclasses.dataclass
class DatasetConfig:
  """A relighting training set: num_objects procedural objects (plus their mirror
  copies when `mirror_copies`), `lightings_per_object` scenes each."""
  num_objects: int = 4
  lightings_per_object: int = 1
  mirror_copies: bool = True
  object_offset: int = 0
  seed: int = 0
  scene: SceneConfig = dataclasses.field(default_factory=lambda: SceneConfig(num_test=0, extra_sets=("relit_gt",)))

  def __post_init__(self):
    counts = {"num_objects": self.num_objects, "lightings_per_object": self.lightings_per_object}
    for name, value in counts.items():
      if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"DatasetConfig.{name} must be an integer >= 1, got {value!r}")
    if isinstance(self.object_offset, bool) or not isinstance(self.object_offset, int) or self.object_offset < 0:
      raise ValueError(f"DatasetConfig.object_offset must be an integer >= 0, got {self.object_offset!r}")

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)


def from_gin(path=None, bindings=(), kind=SceneConfig, with_text: bool = False):
  """Parses gin files (a path or a list) and bindings, returns kind() (and the
  resolved config text if with_text) and clears gin state. Bad files, bindings
  or values raise InputError naming the file (or --gin_param)."""
  from eval.gin_files import bad_value, parse_gin  # noqa: PLC0415
  paths = [] if path is None else [str(p) for p in (path if isinstance(path, (list, tuple)) else [path])]
  with gin.unlock_config():
    try:
      parse_gin(paths, bindings)
      try:
        out = DatasetConfig(scene=SceneConfig()) if kind is DatasetConfig else kind()
      except (ValueError, TypeError) as e:
        raise bad_value(e, paths) from None
      text = gin.config_str()
    finally:
      gin.clear_config()
  return (out, text) if with_text else out


def coerce_scene_config(config) -> SceneConfig:
  """SceneConfig from a SceneConfig, a dict, or a gin file path."""
  if isinstance(config, SceneConfig):
    return config
  if isinstance(config, dict):
    return SceneConfig(**config)
  if isinstance(config, (str, Path)):
    return from_gin(config)
  raise TypeError(f"expected SceneConfig, dict or gin file, got {type(config).__name__}")
