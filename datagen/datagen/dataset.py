"""Dataset mode: many objects x lighting sets for training the relighting model.

Layout:
  DATASET/dataset_config.json   the DatasetConfig (shard-independent)
  DATASET/scenes/<id>/          one scene folder each (eval format), every
                                train frame with extra_images["relit_gt"]
  DATASET/manifest.json         {"format": "mvrelight-dataset", "version": 1,
                                 "scenes": [{"path", "object", "mirror", "num_train",
                                             "image_sets", "resolution", "shard", ...}],
                                 "config": {...}}

Determinism: the plan (scene ids, objects, seeds) depends only on the config;
scene i's seed comes from (config.seed, i) alone and scene i belongs to shard
i % num_shards, so any host renders the same bytes for the same scene.
Resumable: a scene folder is renamed into place complete, with its completion
marker written last inside it; finished scenes are skipped, stale temporary
folders of this shard's scenes are removed.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from datagen.config import DatasetConfig, SceneConfig
from datagen.scene_writer import COMPLETE_MARKER, write_scene
from eval.atomic import atomic_write_text, check_output_dir
from eval.errors import InputError

log = logging.getLogger(__name__)
FORMAT_NAME = "mvrelight-dataset"
VERSION = 1
MANIFEST = "manifest.json"
CONFIG_FILE = "dataset_config.json"
GIN_FILE = "operative_config.gin"


def scene_seed(global_seed: int, index: int) -> int:
  return int(np.random.SeedSequence([int(global_seed), int(index), 0x5CE7E]).generate_state(1)[0])


def object_seed(global_seed: int, object_index: int) -> int:
  return int(np.random.SeedSequence([int(global_seed), int(object_index), 0x0B1EC7]).generate_state(1)[0]) % 10**8


def plan(cfg: DatasetConfig) -> list[dict]:
  """Every scene of the dataset, in global order (index = position)."""
  out = []
  for j in range(cfg.object_offset, cfg.object_offset + cfg.num_objects):
    for lighting in range(cfg.lightings_per_object):
      for mirror in ((False, True) if cfg.mirror_copies else (False,)):
        sid = f"obj{j:05d}_l{lighting:02d}" + ("_mirror" if mirror else "")
        out.append({"index": len(out), "id": sid, "object": f"obj{j:05d}", "mirror": mirror,
                    "asset": f"procedural:{object_seed(cfg.seed, j)}"})
  for e in out:
    e["seed"] = scene_seed(cfg.seed, e["index"])
  return out


def _config_json(cfg: DatasetConfig) -> str:
  return json.dumps({"format": FORMAT_NAME, "version": VERSION, "config": cfg.to_dict()}, indent=1, sort_keys=True)


def _check_or_write_config(root: Path, cfg: DatasetConfig) -> None:
  path = root / CONFIG_FILE
  text = _config_json(cfg)
  if path.exists():
    if json.loads(path.read_text()) != json.loads(text):
      raise InputError(path, "dataset folder was started with a different config; use a new folder or the same config")
    return
  atomic_write_text(path, text)


def _clean_stale(scenes_dir: Path, sid: str) -> None:
  for stale in list(scenes_dir.glob(f".{sid}.*.tmp")) + list(scenes_dir.glob(f".{sid}.*.old")):
    if stale.exists():
      log.info("removing stale partial scene %s", stale)
      shutil.rmtree(stale, ignore_errors=True)


def render_dataset(config, out_dir, shard: int = 0, num_shards: int = 1, *, renderer=None,
                   progress: bool = True, gin_text: str | None = None, max_scenes: int | None = None,
                   overwrite: bool = False) -> dict:
  """Renders this shard's scenes that are not finished; returns the manifest.

  out_dir must be new, empty, or a dataset folder (its CONFIG_FILE, written first) unless
  overwrite (then the dataset is written into it; nothing there is removed).
  max_scenes: stop after rendering this many (tests and smoke runs).
  """
  if isinstance(config, DatasetConfig):
    cfg = config
  else:
    fields = dict(config)
    scene_fields = fields.pop("scene", {})
    cfg = DatasetConfig(**fields, scene=SceneConfig(**scene_fields))
  if not 0 <= shard < num_shards:
    raise ValueError(f"shard must be in [0, num_shards), got shard={shard}, num_shards={num_shards}")
  root = Path(out_dir)
  scenes_dir = root / "scenes"
  check_output_dir(root, CONFIG_FILE, overwrite, overwrite_does="write the dataset into it")
  root.mkdir(parents=True, exist_ok=True)
  _check_or_write_config(root, cfg)  # first: marks the folder as a dataset (other shards, reruns)
  scenes_dir.mkdir(exist_ok=True)
  if gin_text is not None:  # the run's resolved gin config, next to its outputs
    atomic_write_text(root / GIN_FILE, gin_text)
  mine = [e for e in plan(cfg) if e["index"] % num_shards == shard]
  todo = [e for e in mine if not (scenes_dir / e["id"] / COMPLETE_MARKER).exists()]
  log.info("shard %d/%d: %d scenes, %d done, %d to render", shard, num_shards, len(mine), len(mine) - len(todo), len(todo))
  if todo and renderer is None:
    from datagen.render import Renderer  # noqa: PLC0415
    renderer = Renderer(cfg.scene.variant, max_depth=cfg.scene.max_depth)
  bar = None
  if progress:
    from tqdm import tqdm  # noqa: PLC0415
    bar = tqdm(total=len(mine), initial=len(mine) - len(todo), desc=f"datagen shard {shard}/{num_shards}", unit="scene")
  for done, e in enumerate(todo):
    if max_scenes is not None and done >= max_scenes:
      break
    _clean_stale(scenes_dir, e["id"])
    scene_cfg = dataclasses.replace(cfg.scene, name=e["id"], asset=e["asset"], asset_seed=None, mirror=e["mirror"])
    marker = {"index": e["index"], "id": e["id"], "object": e["object"], "mirror": e["mirror"], "seed": e["seed"],
              "num_train": scene_cfg.num_train, "image_sets": sorted(scene_cfg.extra_sets),
              "resolution": scene_cfg.resolution}
    write_scene(scene_cfg, scenes_dir / e["id"], e["seed"], renderer=renderer, marker=marker,
                provenance_extra={"dataset_index": e["index"]})
    if bar is not None:
      bar.update(1)
  if bar is not None:
    bar.close()
  return write_manifest(root, num_shards)


def complete_markers(scenes_dir: Path) -> list[Path]:
  """The completion markers of the scenes renamed into place, sorted.

  A '.ID.*.tmp' folder holds its marker before the rename: a scene still being written
  (another shard's, or one a kill left), not a finished one. pathlib's '*' matches it.
  """
  return sorted(p for p in Path(scenes_dir).glob(f"*/{COMPLETE_MARKER}") if not p.parent.name.startswith("."))


def build_manifest(root, num_shards: int = 1) -> dict:
  """The manifest of every complete scene under root/scenes (sorted by index)."""
  root = Path(root)
  scenes_dir = root / "scenes"
  if not scenes_dir.is_dir():
    raise InputError(root, "not a datagen dataset (no scenes/ folder)")
  config_path = root / CONFIG_FILE
  config = json.loads(config_path.read_text())["config"] if config_path.exists() else {}
  entries = []
  for marker_path in complete_markers(scenes_dir):
    try:
      m = json.loads(marker_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
      raise InputError(marker_path, f"unreadable completion marker ({e})") from None
    scene_json = json.loads((marker_path.parent / "scene.json").read_text())
    entries.append({"path": f"scenes/{marker_path.parent.name}", "object": m["object"], "mirror": bool(m["mirror"]),
                    "num_train": int(m["num_train"]), "image_sets": list(m["image_sets"]),
                    "resolution": int(m["resolution"]), "shard": int(m["index"]) % int(num_shards),
                    "index": int(m["index"]), "material_class": scene_json.get("material_class", "unknown")})
  entries.sort(key=lambda e: e["index"])
  return {"format": FORMAT_NAME, "version": VERSION, "scenes": entries, "config": {**config, "num_shards": int(num_shards)}}


def write_manifest(root, num_shards: int = 1) -> dict:
  manifest = build_manifest(root, num_shards)
  atomic_write_text(Path(root) / MANIFEST, json.dumps(manifest, indent=1))
  return manifest


def load_manifest(root) -> dict:
  """Reads and checks DATASET/manifest.json (for loaders)."""
  path = Path(root) / MANIFEST
  if not path.exists():
    raise InputError(path, "dataset manifest does not exist (run `python -m datagen.cli manifest DATASET`)")
  try:
    data = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise InputError(path, f"cannot parse manifest ({e})") from None
  if data.get("format") != FORMAT_NAME or data.get("version") != VERSION:
    raise InputError(path, f"not a {FORMAT_NAME} v{VERSION} manifest")
  return data


__all__ = ["DatasetConfig", "SceneConfig", "build_manifest", "load_manifest", "plan", "render_dataset", "write_manifest"]
