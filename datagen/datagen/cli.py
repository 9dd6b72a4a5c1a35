"""Command line: render a scene, a built-in scene, a dataset shard, or rebuild a manifest.

  python -m datagen.cli scene --gin_file gin_configs/datagen/small_cpu.gin --out runs/scene --seed 0
  python -m datagen.cli builtin shiny_demo --out runs/demo_scene --size 64
  python -m datagen.cli dataset --gin_file gin_configs/datagen/train_set.gin --out runs/ds --shard 0 --num-shards 4
  python -m datagen.cli manifest runs/ds
"""
from __future__ import annotations

import argparse
import json
import logging
import sys

from datagen import builtins
from eval.errors import int_at_least, run_cli

OVERWRITE_HELP = "replace an existing --out that is not a finished datagen scene (it is deleted)"


def _gin_args(p: argparse.ArgumentParser) -> None:
  p.add_argument("--gin_file", "--gin-file", action="append", default=[], help="gin config file(s)")
  p.add_argument("--gin_param", "--gin-param", action="append", default=[],
                 help="gin binding, e.g. 'SceneConfig.resolution = 32' (repeatable)")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m datagen.cli", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = parser.add_subparsers(dest="command", required=True)
  p = sub.add_parser("scene", help="render one scene folder from a gin config")
  _gin_args(p)
  p.add_argument("--out", required=True, help="scene folder to write (a finished one is replaced whole)")
  p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
  p.add_argument("--seed", type=int, default=0)
  p = sub.add_parser("builtin", help="render a named built-in scene")
  p.add_argument("name", choices=list(builtins.BUILTINS))
  p.add_argument("--out", required=True, help="scene folder to write (a finished one is replaced whole)")
  p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
  p.add_argument("--size", type=int_at_least(1), default=64, help="image width and height in pixels")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--spp", type=int_at_least(1), default=None, help="samples per pixel")
  p = sub.add_parser("dataset", help="render (a shard of) a relighting training set; resumable")
  _gin_args(p)
  p.add_argument("--out", required=True, help="dataset folder (new, empty, or a dataset to resume)")
  p.add_argument("--overwrite", action="store_true",
                 help="write into an existing --out that is not a datagen dataset (nothing there is deleted)")
  p.add_argument("--shard", type=int_at_least(0), default=0, help="this host's shard, in [0, --num-shards)")
  p.add_argument("--num-shards", "--num_shards", type=int_at_least(1), default=1)
  p.add_argument("--max-scenes", type=int_at_least(1), default=None, help="stop after rendering this many scenes")
  p.add_argument("--no-progress", action="store_true")
  p = sub.add_parser("manifest", help="rebuild DATASET/manifest.json from its complete scene folders")
  p.add_argument("dataset")
  p.add_argument("--num-shards", "--num_shards", type=int_at_least(1), default=1, help="for the entries' shard field")
  args = parser.parse_args(argv)
  if args.command == "dataset" and args.shard >= args.num_shards:
    parser.error(f"argument --shard: must be < --num-shards ({args.num_shards}), got {args.shard}")
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  return run_cli(lambda: _run(args))


def _run(args) -> int:
  from datagen import config as config_lib  # noqa: PLC0415
  if args.command == "scene":
    from datagen.scene_writer import write_scene  # noqa: PLC0415
    cfg, text = config_lib.from_gin(args.gin_file or None, args.gin_param, with_text=True)
    scene = write_scene(cfg, args.out, args.seed, progress=True, provenance_extra={"gin": text},
                        overwrite=args.overwrite)
    print(f"wrote {scene.root} ({len(scene.frames)} frames, material_class={scene.material_class})")
  elif args.command == "builtin":
    import datagen  # noqa: PLC0415
    overrides = {"spp": args.spp} if args.spp else {}
    scene = datagen.builtin_scene(args.name, args.out, args.size, seed=args.seed, progress=True,
                                  overwrite=args.overwrite, **overrides)
    print(f"wrote {scene.root} ({len(scene.frames)} frames, material_class={scene.material_class})")
  elif args.command == "dataset":
    from datagen.dataset import render_dataset  # noqa: PLC0415
    cfg, text = config_lib.from_gin(args.gin_file or None, args.gin_param, kind=config_lib.DatasetConfig, with_text=True)
    manifest = render_dataset(cfg, args.out, args.shard, args.num_shards, progress=not args.no_progress,
                              gin_text=text, max_scenes=args.max_scenes, overwrite=args.overwrite)
    print(f"{args.out}: {len(manifest['scenes'])} complete scenes in the manifest")
  elif args.command == "manifest":
    from datagen.dataset import write_manifest  # noqa: PLC0415
    manifest = write_manifest(args.dataset, args.num_shards)
    print(json.dumps({"scenes": len(manifest["scenes"])}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
