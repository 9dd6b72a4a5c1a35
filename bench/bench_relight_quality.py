"""Relighting quality on a datagen scene: relit training views against their ground truth.

  python bench/bench_relight_quality.py --checkpoint relight/checkpoints/tiny [--checkpoint OTHER] \
      [--scene DIR | --size 64] [--steps 20] [--out runs/bench_relight_quality]

Renders datagen's built-in shiny scene (unless --scene is given; it must carry the
`relit_gt` extra images), relights its training views with each checkpoint through
`relight.cli relight`, and scores the relit non-reference views against `relit_gt`
(the same views rendered under the reference lighting) with eval's PSNR/SSIM/LPIPS,
next to the baseline of no relighting at all (the raw inputs against `relit_gt`),
with the seconds each relighting took.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def scores(pred: np.ndarray, gt: np.ndarray) -> dict:
  from eval import metrics
  per_image = metrics.image_metrics(pred, gt, lpips=min(gt.shape[1:3]) >= 16)
  return {k: float(np.mean(per_image.get(k, np.nan))) for k in ("psnr", "ssim", "lpips")}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", action="append", required=True)
  p.add_argument("--scene", type=Path, default=None)
  p.add_argument("--size", type=int, default=64)
  p.add_argument("--steps", type=int, default=20, help="sampler steps")
  p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_relight_quality")
  a = p.parse_args(argv)
  from eval import scene as scene_lib
  from relight import cli as relight_cli
  scene_dir = a.scene
  if scene_dir is None:
    scene_dir = a.out / f"shiny_{a.size}"
    if not (scene_dir / "scene.json").exists():
      os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
      import datagen
      datagen.builtin_scene("shiny_demo", scene_dir, size=a.size)
  scene = scene_lib.load_scene(scene_dir)
  gt = scene_lib.load_split(scene, "train", image_set="relit_gt", color_space="srgb")
  raw = scene_lib.load_split(scene, "train", color_space="srgb")
  keep = np.arange(len(gt.names)) != gt.reference_index  # the reference is an input, not a result
  rows = [("no relighting (raw inputs)", scores(raw.images[keep], gt.images[keep]), 0.0)]
  for k, ckpt in enumerate(a.checkpoint):
    out = a.out / f"relit_{k}"
    t0 = time.perf_counter()
    relight_cli.relight_scene(ckpt, scene_dir, out, steps=a.steps, progress=False)
    seconds = time.perf_counter() - t0
    relit = scene_lib.load_split(scene_lib.load_scene(out), "train", color_space="srgb")
    rows.append((str(ckpt), scores(relit.images[keep], gt.images[keep]), seconds))
  print(f"\n== relit non-reference training views vs relit_gt ({scene_dir}, {int(keep.sum())} views, "
        f"{gt.height}x{gt.width}, {a.steps} sampler steps)")
  print(f"{'method':48s} {'PSNR':>7s} {'SSIM':>6s} {'LPIPS':>6s} {'seconds':>8s}")
  for name, s, sec in rows:
    print(f"{name[-48:]:48s} {s['psnr']:7.2f} {s['ssim']:6.3f} {s['lpips']:6.3f} {sec:8.1f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
