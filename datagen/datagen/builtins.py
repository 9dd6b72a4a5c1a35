"""Named built-in scenes: the README demo and the mirror sphere nerfcast fits."""
from __future__ import annotations

import dataclasses

import numpy as np

from datagen import assets as assets_lib
from datagen import materials as mat
from datagen.config import SceneConfig

BUILTINS = ("shiny_demo", "mirror_sphere")


def shiny_demo_asset() -> assets_lib.Asset:
  """A glossy red bumpy blob with a smooth gold torus around it (fixed, no seed)."""
  rng = np.random.default_rng(20250101)
  blob_v, blob_f, _ = assets_lib._shape_mesh("bumpy", rng)  # noqa: SLF001
  torus_v, torus_f, _ = assets_lib._shape_mesh("torus", rng)  # noqa: SLF001
  tilt = np.radians(25.0)
  rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
  parts = [
      assets_lib.Part(mat.Material("plastic", (0.6, 0.08, 0.05), roughness=0.05), vertices=blob_v * 0.62, faces=blob_f),
      assets_lib.Part(mat.Material("conductor", (1, 1, 1), roughness=0.02, conductor="Au"),
                      vertices=torus_v @ rot.T * 1.05, faces=torus_f),
  ]
  return assets_lib.normalise(assets_lib.Asset("shiny_demo", parts, source="builtin:shiny_demo"))


def builtin_config(name: str, size: int = 64, **overrides) -> SceneConfig:
  if name == "shiny_demo":
    cfg = SceneConfig(name="shiny_demo", asset="builtin:shiny_demo", num_train=16, num_test=8, resolution=size,
                      spp=16, lights=("studio", "overcast", "low_key", "sunsky"), reference_light="studio",
                      extra_sets=("relit_gt",))
  elif name == "mirror_sphere":
    cfg = SceneConfig(name="mirror_sphere", asset="mirror_sphere", num_train=16, num_test=8, resolution=size,
                      spp=16, lights=("studio",), single_light=True, augment=False, extra_sets=(), max_depth=4)
  else:
    raise ValueError(f"unknown built-in scene {name!r}; choose from {BUILTINS}")
  return dataclasses.replace(cfg, **overrides)


def builtin_asset(name: str) -> assets_lib.Asset:
  if name == "shiny_demo":
    return shiny_demo_asset()
  if name == "mirror_sphere":
    return assets_lib.sphere_asset(mat.mirror(), 1.0, name="mirror_sphere")
  raise ValueError(f"unknown built-in scene {name!r}; choose from {BUILTINS}")
