"""nerfcast bench: train/render rays per second, and test PSNR against training seconds.

  python bench/bench_nerfcast.py [--quick] [--budgets 60,120,300] [--size 64]
      [--variants full,no_reflections,appearance_embedding] [--scenes shiny,standard]
      [--image_set relit_gt] [--out runs/bench_nerfcast]

Part 1 (throughput, 1 device, the cpu_small model at fixed samples per ray):
rays/s of one jitted train step and of chunked rendering, for each variant,
with the ratio to the no_reflections baseline measured in the same process.
Part 2 (error against run time): each variant trained on the small shiny scene
(datagen "shiny_demo") and the small standard scene (eval's toy sphere, marked
"standard", so the skips drop cone casting there); at each budget of training
seconds (compilation included, evaluation excluded) all test views are scored
through eval (PSNR, SSIM, LPIPS-alex). Prints a table and writes it as CSV.
Run real figures under `flock /tmp/bench.lock`; timings on a shared machine are noisy.
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np

VARIANT_FILES = {"full": "full.gin", "no_reflections": "no_reflections.gin",
                 "appearance_embedding": "appearance_embedding.gin", "no_embedding": "no_embedding.gin"}
ROOT = Path(__file__).resolve().parents[1]


EXTRA_GIN_FILES: list[str] = []  # --quick adds the tiny test model


def _parse_variant(variant: str, extra_bindings=()):
  from nerfcast import train as train_lib
  train_lib.parse_gin([str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), *EXTRA_GIN_FILES,
                       str(ROOT / "gin_configs/nerfcast" / VARIANT_FILES[variant])],
                      ["TrainConfig.num_devices = 1", *extra_bindings])


def make_scenes(out: Path, size: int, names) -> dict:
  from eval.toy_scene import write_toy_scene
  scenes = {}
  for name in names:
    path = out / "scenes" / f"{name}_{size}"
    if not (path / "scene.json").exists():
      if name == "shiny":
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
        import datagen
        datagen.builtin_scene("shiny_demo", path, size=size)
      elif name == "standard":
        write_toy_scene(path, num_train=16, num_test=8, size=size)
      else:
        raise SystemExit(f"unknown scene {name!r} (shiny, standard)")
    scenes[name] = path
  return scenes


def throughput(scene: Path, variants, batch: int, steps: int, extra) -> list[dict]:
  import jax
  from nerfcast import render_views
  from nerfcast import train as train_lib
  rows = []
  for variant in variants:
    _parse_variant(variant, [f"TrainConfig.batch_size = {batch}", *extra])
    trainer = train_lib.Trainer(scene, train_config=train_lib.TrainConfig(),
                                skip_config=train_lib.skips_lib.SkipConfig(enabled=False))
    jax.block_until_ready(trainer.train_step()["loss"])  # compile
    t0 = time.perf_counter()
    for _ in range(steps):
      stats = trainer.train_step()
    jax.block_until_ready(stats["loss"])
    train_rays = batch * steps / (time.perf_counter() - t0)
    fn = render_views.make_render_chunk(trainer.model_graphdef, trainer.mesh)
    rays = {k: v[0] for k, v in trainer.data.test.rays.items()}
    render_views.render_rays(fn, trainer.model_state, rays, trainer.mesh, trainer.config.render_chunk)  # compile
    t0 = time.perf_counter()
    render_views.render_rays(fn, trainer.model_state, rays, trainer.mesh, trainer.config.render_chunk)
    render_rays = rays["image_ids"].size / (time.perf_counter() - t0)
    samples = getattr(trainer.model_config, "num_samples", "?")
    rows.append({"variant": variant, "samples": samples, "train_rays_s": train_rays, "render_rays_s": render_rays})
  base = next((r for r in rows if r["variant"] == "no_reflections"), rows[0])
  print(f"\n== throughput (1 device, batch {batch}, samples per ray {rows[0]['samples']})")
  print(f"{'variant':22s} {'train rays/s':>13s} {'ratio':>6s} {'render rays/s':>14s} {'ratio':>6s}")
  for r in rows:
    print(f"{r['variant']:22s} {r['train_rays_s']:13.0f} {r['train_rays_s'] / base['train_rays_s']:6.2f} "
          f"{r['render_rays_s']:14.0f} {r['render_rays_s'] / base['render_rays_s']:6.2f}")
  return rows


def psnr_vs_time(scenes: dict, variants, budgets, image_set, extra) -> list[dict]:
  import jax
  from nerfcast import data as data_lib
  from nerfcast import train as train_lib
  rows = []
  for scene_name, scene in scenes.items():
    for variant in variants:
      _parse_variant(variant, extra)
      config = train_lib.TrainConfig()
      trainer = train_lib.Trainer(scene, train_config=config,
                                  data_config=data_lib.DataConfig(image_set=image_set),
                                  skip_config=train_lib.skips_lib.SkipConfig())
      pending = list(budgets)
      train_seconds = first_step = 0.0
      while pending and trainer.step < 10 ** 9:
        t0 = time.perf_counter()
        jax.block_until_ready(trainer.train_step()["loss"])
        dt = time.perf_counter() - t0
        train_seconds += dt
        first_step = first_step or dt  # the compiling step
        if train_seconds >= pending[0]:
          budget = pending.pop(0)
          m = trainer.evaluate(lpips=True)
          row = {"scene": scene_name, "variant": variant, "budget_s": budget, "step": trainer.step,
                 "train_seconds": round(train_seconds, 1), **{k: round(v, 4) for k, v in m.items()},
                 "skips": "; ".join(s.split(":")[0] for s in trainer.skips)}
          rows.append(row)
          print(f"{scene_name:9s} {variant:22s} {budget:6.0f}s step {trainer.step:6d} "
                f"PSNR {m['psnr']:6.2f} SSIM {m['ssim']:.3f} LPIPS {m.get('lpips', float('nan')):.3f}", flush=True)
      # Steady-state throughput of this very run (compiled by now).
      steady = config.batch_size * (trainer.step - 1) / max(train_seconds - first_step, 1e-9)
      t0 = time.perf_counter()
      trainer.render_test([0])
      render = trainer.data.test.rays["image_ids"][0].size / (time.perf_counter() - t0)
      for row in rows:
        if row["scene"] == scene_name and row["variant"] == variant:
          row.update(train_rays_s=round(steady), render_rays_s=round(render), compile_s=round(first_step, 1))
      print(f"{scene_name:9s} {variant:22s} train {steady:8.0f} rays/s (batch {config.batch_size}), render "
            f"{render:8.0f} rays/s, first step (compile) {first_step:.0f} s", flush=True)
  return rows


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--quick", action="store_true",
                      help="short check: tiny model, 16x16 standard scene, full vs no_reflections, 1 s and 2 s budgets")
  parser.add_argument("--budgets", default="60,120,300", help="training-second marks, comma-separated")
  parser.add_argument("--size", type=int, default=64)
  parser.add_argument("--variants", default="full,no_reflections,appearance_embedding")
  parser.add_argument("--scenes", default="shiny,standard")
  parser.add_argument("--image_set", default=None, help="train on this extra_images set (default: raw images)")
  parser.add_argument("--batch", type=int, default=1024, help="rays per train step in the throughput part")
  parser.add_argument("--steps", type=int, default=10, help="timed train steps in the throughput part")
  parser.add_argument("--skip_throughput", action="store_true")
  parser.add_argument("--throughput_only", action="store_true", help="part 1 only")
  parser.add_argument("--gin_bindings", nargs="*", default=[], help="extra bindings for every run")
  parser.add_argument("--out", default=str(ROOT / "runs" / "bench_nerfcast"))
  args = parser.parse_args(argv)
  budgets = sorted(float(b) for b in args.budgets.split(","))
  size, batch, steps = args.size, args.batch, args.steps
  extra = list(args.gin_bindings)
  if args.quick:  # checks the script end to end: tiny model, the standard scene, two variants
    budgets, size, batch, steps = [1.0, 2.0], 16, 256, 3
    extra += ["TrainConfig.batch_size = 256"]
    EXTRA_GIN_FILES.append(str(ROOT / "gin_configs/nerfcast/test_tiny.gin"))
    args.scenes, args.variants = "standard", "full,no_reflections"
  variants = args.variants.split(",")
  for v in variants:
    if v not in VARIANT_FILES:
      raise SystemExit(f"unknown variant {v!r}; choose from {sorted(VARIANT_FILES)}")
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  import logging
  logging.basicConfig(level=logging.WARNING)
  import jax
  print(f"devices: {jax.devices()} cpu cores: {os.cpu_count()} (machine may be shared: timings noisy)")
  scenes = make_scenes(out, size, args.scenes.split(","))
  if not args.skip_throughput:
    throughput(next(iter(scenes.values())), variants, batch, steps, extra)
  if args.throughput_only:
    return 0
  print(f"\n== test PSNR against training seconds ({size}x{size}, image set {args.image_set or 'raw'})")
  rows = psnr_vs_time(scenes, variants, budgets, args.image_set, extra)
  with open(out / "psnr_vs_time.csv", "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
    writer.writeheader()
    writer.writerows(rows)
  print(f"\nwrote {out / 'psnr_vs_time.csv'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
