"""datagen bench: Monte Carlo error against run time, overhead over bare mi.render,
and images/s per layout and variant.

  python bench/bench_datagen.py            # real figures (run under flock /tmp/bench.lock)
  python bench/bench_datagen.py --quick    # seconds, for checking

1. Error vs time: the shiny demo object under a fixed studio map, one view;
   RMSE (linear, premultiplied RGB) at spp 4/16/64/256 against a 1024-spp
   reference rendered with another seed, next to the seconds per render.
2. Overhead: datagen's Renderer.render (scene dict, sensor, render, decode) and a
   whole write_scene (plus file writes) per image, over the bare mi.render of a
   prebuilt scene and sensor at the same spp and size. Target: <= 1.10.
3. images/s for the small layout (64 px, 16 spp, full 16+8 views + relit_gt)
   and the paper layout (512 px, measured on 2 images at low spp), for the
   llvm and scalar variants (scalar in a subprocess: one variant per process).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for member in ("eval", "datagen"):
  sys.path.insert(0, str(ROOT / member))


def _min_time(fn, repeats: int) -> tuple[float, object]:
  """Fastest of `repeats` runs: on a shared machine other load only adds time."""
  times, out = [], None
  for _ in range(repeats):
    t = time.perf_counter()
    out = fn()
    times.append(time.perf_counter() - t)
  return float(np.min(times)), out


def setup(size: int, variant: str | None):
  from datagen import assets, cameras, envmaps
  from datagen.render import Renderer
  from eval import cameras as eval_cameras
  renderer = Renderer(variant)
  asset = assets.shiny_demo_asset()
  env = envmaps.studio(np.random.default_rng(1), 64)
  intr = cameras.intrinsics_for(cameras.fov_to_fill(3.0), size)
  c2w = eval_cameras.look_at([2.2, -1.6, 1.2], [0, 0, 0])
  return renderer, asset, env, intr, c2w


def error_vs_time(size, spps, ref_spp, repeats, variant=None):
  renderer, asset, env, intr, c2w = setup(size, variant)
  scene = renderer.scene(asset, env)
  ref = renderer.render_raw(scene, renderer.sensor(c2w, intr, ref_spp), seed=12345)[..., :3]
  rows = []
  for spp in spps:
    sensor = renderer.sensor(c2w, intr, spp)
    renderer.render_raw(scene, sensor, seed=0)  # warm-up (kernel compile)
    seconds, raw = _min_time(lambda: renderer.render_raw(scene, sensor, seed=1), repeats)
    rmse = float(np.sqrt(np.mean((raw[..., :3] - ref) ** 2)))
    rows.append({"spp": spp, "seconds": seconds, "rmse": rmse})
  return rows


def overhead(size, spp, repeats, variant=None):
  from datagen.config import SceneConfig
  from datagen.scene_writer import write_scene
  renderer, asset, env, intr, c2w = setup(size, variant)
  mi = renderer.mi
  scene, sensor = renderer.scene(asset, env), renderer.sensor(c2w, intr, spp)
  def bare():
    return np.array(mi.render(scene, sensor=sensor, integrator=renderer.integrator, seed=1, spp=spp))
  bare()
  renderer.render(asset, env.copy(), c2w, intr, spp, 1)
  # interleaved, so that load changes hit both alike; a fresh map object each time:
  # datagen builds the scene, as for every new lighting
  bare_times, render_times = [], []
  for _ in range(repeats):
    bare_times.append(_min_time(bare, 1)[0])
    render_times.append(_min_time(lambda: renderer.render(asset, env.copy(), c2w, intr, spp, 1), 1)[0])
  t_bare, t_render = min(bare_times), min(render_times)
  cfg = SceneConfig(num_train=repeats, num_test=0, resolution=size, spp=spp, lights=("studio",), extra_sets=(),
                    env_height=64)
  with tempfile.TemporaryDirectory() as tmp:
    write_scene(dataclasses.replace(cfg, num_train=1), Path(tmp) / "warm", renderer=renderer, asset=asset)
    t = time.perf_counter()
    write_scene(cfg, Path(tmp) / "s", renderer=renderer, asset=asset)
    t_scene = (time.perf_counter() - t) / repeats
  return {"size": size, "spp": spp, "bare_s": t_bare, "render_s": t_render, "write_scene_per_image_s": t_scene,
          "render_ratio": t_render / t_bare, "write_scene_ratio": t_scene / t_bare}


def images_per_second(layouts, variant=None):
  from datagen import assets
  from datagen.config import SceneConfig
  from datagen.scene_writer import write_scene
  from datagen.render import Renderer
  renderer = Renderer(variant)
  asset = assets.shiny_demo_asset()
  out = []
  with tempfile.TemporaryDirectory() as tmp:
    for name, fields in layouts:
      cfg = SceneConfig(**fields)
      write_scene(dataclasses.replace(cfg, num_train=1, num_test=0, extra_sets=(), resolution=8, spp=1),
                  Path(tmp) / f"warm_{name}", renderer=renderer, asset=asset)
      images = cfg.num_train + cfg.num_test + (cfg.num_train - 1 if "relit_gt" in cfg.extra_sets else 0)
      t = time.perf_counter()
      write_scene(cfg, Path(tmp) / name, renderer=renderer, asset=asset)
      seconds = time.perf_counter() - t
      out.append({"layout": name, "variant": renderer.variant, "images": images, "seconds": seconds,
                  "images_per_s": images / seconds, **{k: fields[k] for k in ("resolution", "spp")}})
  return out


def layouts(quick: bool):
  if quick:
    return [("small", dict(num_train=2, num_test=1, resolution=16, spp=4, extra_sets=("relit_gt",), env_height=16)),
            ("paper", dict(num_train=1, num_test=1, resolution=32, spp=2, extra_sets=(), env_height=16))]
  return [("small", dict(num_train=16, num_test=8, resolution=64, spp=16, extra_sets=("relit_gt",), env_height=64)),
          ("paper", dict(num_train=1, num_test=1, resolution=512, spp=16, extra_sets=(), env_height=256))]


def main() -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--quick", action="store_true", help="tiny sizes, runs in seconds")
  p.add_argument("--variants", default="llvm_ad_rgb,scalar_rgb")
  p.add_argument("--images-only", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--variant", default=None, help=argparse.SUPPRESS)
  p.add_argument("--json", default=None, help="also write the figures to this JSON file")
  p.add_argument("--sections", default="error,overhead,images", help="comma-separated subset to run")
  args = p.parse_args()
  if args.images_only:  # child process for one variant
    print("JSON" + json.dumps(images_per_second(layouts(args.quick), args.variant)))
    return 0
  size, spps, ref_spp, repeats = (32, [4, 16], 64, 2) if args.quick else (128, [4, 16, 64, 256], 1024, 3)
  print(f"# datagen bench ({'quick' if args.quick else 'full'}), {os.cpu_count()} CPUs; machine may be shared")
  first = args.variants.split(",")[0]
  sections = set(args.sections.split(","))
  rows, ov, results = [], {}, []
  if "error" in sections:
    rows = error_vs_time(size, spps, ref_spp, repeats, first)
    print(f"\n## error vs time ({first}, {size}x{size}, reference {ref_spp} spp)")
    print("| spp | seconds | RMSE | RMSE x sqrt(spp) |")
    print("|---:|---:|---:|---:|")
    for r in rows:
      print(f"| {r['spp']} | {r['seconds']:.3f} | {r['rmse']:.4f} | {r['rmse'] * np.sqrt(r['spp']):.3f} |", flush=True)
  if "overhead" in sections:
    ov = overhead(size if args.quick else 256, 16 if args.quick else 64, repeats + 2, first)
    print(f"\n## overhead over bare mi.render ({first}, {ov['size']}x{ov['size']}, {ov['spp']} spp, fastest of {repeats + 2})")
    print(f"bare mi.render {ov['bare_s']:.3f}s | Renderer.render {ov['render_s']:.3f}s (ratio {ov['render_ratio']:.3f})"
          f" | write_scene per image {ov['write_scene_per_image_s']:.3f}s (ratio {ov['write_scene_ratio']:.3f}); target <= 1.10",
          flush=True)
  for variant in (args.variants.split(",") if "images" in sections else []):
    cmd = [sys.executable, __file__, "--images-only", "--variant", variant] + (["--quick"] if args.quick else [])
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT / "eval"), str(ROOT / "datagen"), os.environ.get("PYTHONPATH", "")])})
    if out.returncode != 0:
      print(f"{variant}: failed\n{out.stderr[-2000:]}")
      continue
    results += json.loads(out.stdout.split("JSON", 1)[1])
  print("\n## images/s (write_scene, all files)")
  print("| layout | variant | resolution | spp | images | seconds | images/s |")
  print("|---|---|---:|---:|---:|---:|---:|")
  for r in results:
    print(f"| {r['layout']} | {r['variant']} | {r['resolution']} | {r['spp']} | {r['images']} | {r['seconds']:.2f} | {r['images_per_s']:.3f} |")
  if args.json:
    Path(args.json).write_text(json.dumps({"error_vs_time": rows, "overhead": ov, "images_per_s": results}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
