"""Named built-in scenes: the README demo, its matte twin and the mirror sphere nerfcast fits.

Their objects live with the other assets (datagen.assets.builtin_asset, the
"builtin:<name>" spec); this module only holds the scene configs."""
from __future__ import annotations

import dataclasses

from datagen.config import SceneConfig

BUILTINS = ("shiny_demo", "diffuse_demo", "mirror_sphere", "mirror_demo", "gold_knot")


def builtin_config(name: str, size: int = 64, **overrides) -> SceneConfig:
  if name == "shiny_demo":
    # 256 samples per pixel: at 16 the Monte Carlo noise alone held a perfect reconstruction's test
    # PSNR near 26 dB (64 px renders cost ~10 s either way).
    cfg = SceneConfig(name="shiny_demo", asset="builtin:shiny_demo", num_train=16, num_test=8, resolution=size,
                      spp=256, lights=("studio", "overcast", "low_key", "sunsky"), reference_light="studio",
                      extra_sets=("relit_gt",))
  elif name == "diffuse_demo":
    # The demo's shapes in matte paint under one light: the diffuse reference of nerfcast's bench.
    cfg = SceneConfig(name="diffuse_demo", asset="builtin:diffuse_demo", num_train=16, num_test=8,
                      resolution=size, spp=256, lights=("studio",), single_light=True, augment=False,
                      extra_sets=())
  elif name == "mirror_demo":
    # The demo's shapes as perfect mirrors under one sun and sky, every frame lit alike: what the
    # surfaces show is the sky, the horizon, the ground and each other (near-field reflections),
    # the case cone casting exists for; shiny_demo's soft studio light makes its highlights broad.
    cfg = SceneConfig(name="mirror_demo", asset="builtin:shiny_demo", mirror=True, num_train=16, num_test=8,
                      resolution=size, spp=256, lights=("sunsky",), single_light=True, augment=False,
                      extra_sets=())
  elif name == "gold_knot":
    # A rough gold knot under one studio map, 32 training views, every frame lit alike: a metal whose
    # highlights are blurred by its roughness and whose loops reflect each other (nerfcast's bench).
    cfg = SceneConfig(name="gold_knot", asset="builtin:gold_knot", num_train=32, num_test=8, resolution=size,
                      spp=128, lights=("studio",), single_light=True, augment=False, extra_sets=())
  elif name == "mirror_sphere":
    cfg = SceneConfig(name="mirror_sphere", asset="mirror_sphere", num_train=16, num_test=8, resolution=size,
                      spp=16, lights=("studio",), single_light=True, augment=False, extra_sets=(), max_depth=4)
  else:
    raise ValueError(f"unknown built-in scene {name!r}; choose from {BUILTINS}")
  return dataclasses.replace(cfg, **overrides)
