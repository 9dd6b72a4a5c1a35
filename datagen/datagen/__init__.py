"""datagen: Mitsuba 3 renderer for multi-illumination scenes and relighting training sets.

Public API (mitsuba is imported only when something renders):
  render_scene(config_or_gin_file, out_dir, seed=0) -> eval.scene.Scene
  builtin_scene(name="shiny_demo" | "diffuse_demo" | "mirror_sphere" | "mirror_demo" | "gold_knot", out_dir, size=64, ...) -> eval.scene.Scene
  render_dataset(dataset_config, out_dir, shard=0, num_shards=1) -> manifest dict
"""
from __future__ import annotations


def render_scene(config_or_gin_file, out_dir, seed: int = 0, *, renderer=None, progress: bool = False):
  """Renders one scene folder from a SceneConfig, a dict of its fields, or a gin file."""
  from datagen.scene_writer import write_scene  # noqa: PLC0415
  return write_scene(config_or_gin_file, out_dir, seed, renderer=renderer, progress=progress)


def builtin_scene(name: str = "shiny_demo", out_dir=None, size: int = 64, *, seed: int = 0, renderer=None,
                  progress: bool = False, overwrite: bool = False, **overrides):
  """Renders a named built-in scene ("shiny_demo": the README demo; "mirror_sphere":
  a perfect-mirror unit sphere under one known studio map, every frame lit alike; "mirror_demo":
  the demo's shapes as perfect mirrors under one sun and sky, every frame lit alike; "gold_knot": a
  rough gold knot under one studio map, every frame lit alike).
  An existing out_dir that is not a finished datagen scene is refused unless overwrite."""
  from datagen.builtins import builtin_config  # noqa: PLC0415
  from datagen.scene_writer import write_scene  # noqa: PLC0415
  if out_dir is None:
    raise ValueError("builtin_scene needs out_dir")
  cfg = builtin_config(name, size, **overrides)
  return write_scene(cfg, out_dir, seed, renderer=renderer, progress=progress, overwrite=overwrite)


def render_dataset(config, out_dir, shard: int = 0, num_shards: int = 1, **kwargs):
  from datagen.dataset import render_dataset as _render  # noqa: PLC0415
  return _render(config, out_dir, shard=shard, num_shards=num_shards, **kwargs)
