"""nerfcast bench: time to quality, throughput, compile time, and where a step's time goes.

  python bench/bench_nerfcast.py [--quick] [--budgets 30,60,120,180,300] [--size 64] [--views 64]
      [--variants full,no_reflections] [--scenes diffuse,shiny] [--profile] [--out runs/bench_nerfcast]
      [--step_marks 200,350,500,650] [--overwrite]
  python bench/bench_nerfcast.py --skip_rules [--rule_budgets 30,60,90,120] [--rule_seeds 0,1] \
      [--rules 'normal field']  # part 4 only (--rules: only the rules whose name holds one of these)
  python bench/bench_nerfcast.py --base paper --throughput_only --scenes diffuse --steps 5 \
      --gin_bindings 'TrainConfig.render_chunk = 4096'  # part 1 at Zip-NeRF sizes, beside camp_zipnerf

Scenes (rendered once by datagen, 256 samples per pixel): "diffuse" is the
built-in `diffuse_demo` (matte, one light), fitted on its own images; "shiny"
is the built-in `shiny_demo` (glossy blob and gold torus), fitted on its
`relit_gt` images (every view under the reference lighting); "mirror" is the
built-in `mirror_demo` (the same shapes as perfect mirrors under one sun and sky,
fitted on its own images: sharp reflections of the sky, the horizon and of each
other, which shiny_demo's soft studio light does not give); "goldknot" is the
built-in `gold_knot` (a rough gold knot under one studio map, its loops seen in
each other, fitted on its own images); "shinyraw" is shiny_demo fitted on its own
images (each view under another lighting: per-image embeddings); "standard" is
eval's analytic toy sphere. `--views` training views each (issue 11: 16-64).
Part 1 (throughput, 1 device, the cpu_small model): train and render rays/s per
variant, the ratio to no_reflections measured in the same process, and render
cost per ray against the train step's. `--base paper` layers the variants on
paper.gin instead (Zip-NeRF sizes: 2^21-row tables, 10 levels to 8192, 64/64/32
samples, 6 multisamples) and prints the ratios to camp_zipnerf's figures at the
same sizes, quoted from a measured run (camp is not installed here).
Part 2 (error against run time): each variant trained on each scene, each run in a
fresh process (as a user's run: nothing traced or compiled by another run); at each
budget of training seconds (compilation included, evaluation excluded) all test
views are scored (PSNR, SSIM, LPIPS-alex); with `--step_marks` at step counts
instead (PSNR per step, which a shared machine's load does not change). Prints the table beside the targets
and the camp_zipnerf figures quoted from a measured run, and writes CSV.
Part 3 (`--profile`): the step's milliseconds as cpu_small's speed-ups are
undone one at a time (a profile by stage, by ablation), with the ratio to the
shipped config.
Part 4 (`--skip_rules`): each rule of nerfcast.skips on a scene it fires on, the rule
on (the default) against the rule off, at equal training seconds: PSNR at each budget,
ms per step, and the seconds the rule saves (how much sooner the rule-on run reaches
the rule-off run's PSNR at the last budget). A rule that loses more than 0.3 dB at equal
time is wrong (issue 12), whatever it saves; the table says so. The runs use cpu_small
with the model's defaults (shading embeddings, cone casting: what the rules act on).
Parts 1 and 3 time steps the same way (timed_steps). --out is the bench's own
folder (marked by bench_nerfcast.json): an existing folder of other files is
refused unless --overwrite.
Run real figures on an otherwise idle machine; timings on a shared one are noisy.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# "default": cpu_small.gin alone, the model's defaults (what the skip rules change).
VARIANT_FILES = {"default": None, "full": "full.gin", "no_reflections": "no_reflections.gin",
                 "appearance_embedding": "appearance_embedding.gin", "no_embedding": "no_embedding.gin"}
ROOT = Path(__file__).resolve().parents[1]
MARKER = "bench_nerfcast.json"  # marks --out as this bench's folder (eval.atomic.check_output_dir)


EXTRA_GIN_FILES: list[str] = []  # --quick adds the tiny test model
BASE_CONFIG = ["cpu_small.gin"]  # --base paper: the Zip-NeRF-size model (gin_configs/nerfcast/paper.gin)


def _child_init(base_config: str, extra_gin_files: list[str]) -> None:
  import logging
  from launch.steps import die_with_parent
  # A bench stopped by a signal must not leave its run training on: it would hold a core
  # and keep writing into the bench's folder.
  die_with_parent()
  logging.basicConfig(level=logging.WARNING)
  BASE_CONFIG[0] = base_config
  EXTRA_GIN_FILES[:] = extra_gin_files


def in_fresh_process(fn, *args, **kwargs):
  """fn(*args, **kwargs) in a new Python process, which pays its own tracing and compiling
  as a user's `nerfcast.train` does. Within one process a later run reuses what an earlier
  one traced (jnp's inner jitted functions and more): no_reflections' compile + first step
  measured 7.5-7.6 s after full in the same process, 8.1-8.4 s in its own (2026-12-21,
  gold_knot and shiny_demo), a head start for whichever variant ran second."""
  import concurrent.futures
  import multiprocessing
  with concurrent.futures.ProcessPoolExecutor(
      1, mp_context=multiprocessing.get_context("spawn"), initializer=_child_init,
      initargs=(BASE_CONFIG[0], list(EXTRA_GIN_FILES))) as pool:
    return pool.submit(fn, *args, **kwargs).result()


def _parse_variant(variant: str, extra_bindings=()):
  from nerfcast import train as train_lib
  variant_file = VARIANT_FILES[variant]
  train_lib.parse_gin([str(ROOT / "gin_configs/nerfcast" / BASE_CONFIG[0]), *EXTRA_GIN_FILES,
                       *([str(ROOT / "gin_configs/nerfcast" / variant_file)] if variant_file else [])],
                      ["TrainConfig.num_devices = 1", *extra_bindings])


BUILTIN_OF = {"diffuse": "diffuse_demo", "shiny": "shiny_demo", "mirror": "mirror_demo", "goldknot": "gold_knot",
              "shinyraw": "shiny_demo"}
IMAGE_SET_OF = {"diffuse": None, "shiny": "relit_gt", "mirror": None, "goldknot": None, "standard": None,
                "shinyraw": None}
SCENE_DIR_OF = {"shinyraw": "shiny"}  # the same rendered scene, fitted on another image set
# Issue 11's targets: test PSNR within 3 minutes of training on 2 cores.
TARGET_PSNR = {"diffuse": 30.0, "shiny": 28.0}
# camp_zipnerf scaled to cpu_small's sizes, same scoring, measured side by side with nerfcast on
# a 64 px gold rough-metal knot (32 training views, one HDR map) on this machine (issue 11).
CAMP_QUOTED = "camp_zipnerf at cpu_small sizes, gold knot 64 px: 11.67 / 15.29 / 15.61 dB at 60 / 120 / 300 s (compile 58 s)"
# camp_zipnerf at its default Zip-NeRF sizes (hash 2^21, 10 levels to 8192, 64/64/32 samples,
# 6 multisamples), 1024 rays, 1 CPU device, measured side by side with nerfcast in issue 11: the
# figures `--base paper --throughput_only` is compared with (target: nerfcast >= 1.5x, no reflections).
CAMP_ZIPNERF_SIZES = {"train_rays_s": 89.9, "render_rays_s": 296.0}


def make_scenes(out: Path, size: int, names, views: int) -> dict:
  from eval.toy_scene import write_toy_scene
  scenes = {}
  for name in names:
    path = out / "scenes" / f"{SCENE_DIR_OF.get(name, name)}_{size}_{views}v"
    if not (path / "scene.json").exists():
      if name in BUILTIN_OF:
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
        import datagen
        datagen.builtin_scene(BUILTIN_OF[name], path, size=size, num_train=views)
      elif name == "standard":
        write_toy_scene(path, num_train=views, num_test=8, size=size)
      else:
        raise SystemExit(f"unknown scene {name!r} ({', '.join([*BUILTIN_OF, 'standard'])})")
    scenes[name] = path
  return scenes


def _BOX_ONLY_SKIPS():
  """Throughput and profile runs keep each variant's cones and embeddings; masks still bound the box."""
  from nerfcast import skips as skips_lib
  return skips_lib.SkipConfig(skip_cone_casting_if_diffuse=False, no_embeddings_if_lit_alike=False)


def timed_steps(scene: Path, variant: str, bindings, image_set, steps: int, warmup: int = 2):
  """(trainer, seconds of each of `steps` train steps) for a variant with these bindings.

  The trainer keeps the variant's cones and embeddings (_BOX_ONLY_SKIPS); the first
  `warmup` steps (compilation) are not timed. Parts 1 and 3 both time steps this way.
  """
  import jax
  from nerfcast import data as data_lib
  from nerfcast import train as train_lib
  _parse_variant(variant, bindings)
  trainer = train_lib.Trainer(scene, train_config=train_lib.TrainConfig(),
                              data_config=data_lib.DataConfig(image_set=image_set),
                              skip_config=_BOX_ONLY_SKIPS())
  for _ in range(warmup):
    jax.block_until_ready(trainer.train_step()["loss"])
  times = []
  for _ in range(steps):
    t0 = time.perf_counter()
    jax.block_until_ready(trainer.train_step()["loss"])
    times.append(time.perf_counter() - t0)
  return trainer, times


def throughput(scene: Path, variants, batch: int, steps: int, extra, image_set) -> list[dict]:
  from nerfcast import render_views
  rows = []
  for variant in variants:
    trainer, times = timed_steps(scene, variant, [f"TrainConfig.batch_size = {batch}", *extra], image_set, steps)
    train_rays = batch * steps / sum(times)
    fn = render_views.make_render_chunk(trainer.model_graphdef, trainer.mesh)
    rays = {k: v[0] for k, v in trainer.data.test.rays.items()}
    render_views.render_rays(fn, trainer.model_state, rays, trainer.mesh, trainer.config.render_chunk)  # compile
    t0 = time.perf_counter()
    render_views.render_rays(fn, trainer.model_state, rays, trainer.mesh, trainer.config.render_chunk)
    render_rays = rays["image_ids"].size / (time.perf_counter() - t0)
    samples = getattr(trainer.model_config, "num_samples", "?")
    rows.append({"variant": variant, "samples": samples, "train_rays_s": train_rays, "render_rays_s": render_rays})
  base = next((r for r in rows if r["variant"] == "no_reflections"), rows[0])
  full_target = 1.5 if BASE_CONFIG[0] == "paper.gin" else 1.3  # issue 11: at paper sizes / at the CPU config
  print(f"\n== throughput ({BASE_CONFIG[0]}, 1 device, batch {batch}, samples per ray {rows[0]['samples']}; "
        f"targets: full step <= {full_target}x no_reflections, render per ray <= 2x the train step's)")
  print(f"{'variant':22s} {'train rays/s':>13s} {'step cost':>10s} {'render rays/s':>14s} {'ratio':>6s} "
        f"{'render/train cost per ray':>26s}")
  for r in rows:
    print(f"{r['variant']:22s} {r['train_rays_s']:13.0f} {base['train_rays_s'] / r['train_rays_s']:9.2f}x "
          f"{r['render_rays_s']:14.0f} {r['render_rays_s'] / base['render_rays_s']:6.2f} "
          f"{r['train_rays_s'] / r['render_rays_s']:25.2f}x")
  if BASE_CONFIG[0] == "paper.gin":
    camp = CAMP_ZIPNERF_SIZES
    print(f"camp_zipnerf at Zip-NeRF sizes (quoted, issue 11): {camp['train_rays_s']} train rays/s, "
          f"{camp['render_rays_s']} render rays/s; target: no_reflections >= 1.5x camp")
    for r in rows:
      print(f"  {r['variant']:20s} train {r['train_rays_s'] / camp['train_rays_s']:.2f}x camp, "
            f"render {r['render_rays_s'] / camp['render_rays_s']:.2f}x camp")
  return rows


# Part 3: each entry undoes one of cpu_small.gin's speed-ups on top of the previous one.
PROFILE_STEPS = (
    ("cpu_small (shipped)", []),
    ("+ normal tie trains density (2nd derivative)", ["NerfCastConfig.density_normal_grad = True"]),
    ("+ 2 proposal levels (32, 32, 16)", ["NerfCastConfig.num_samples = (32, 32, 16)"]),
    ("+ 3 multisamples", ["NerfCastConfig.num_multisamples = 3"]),
    ("+ no visual hull (whole box per ray)", ["DataConfig.hull_resolution = 0"]),
)


def profile(scene: Path, variant: str, batch: int, steps: int, extra, image_set) -> list[dict]:
  rows, bindings = [], [f"TrainConfig.batch_size = {batch}", *extra]
  for label, more in PROFILE_STEPS:
    bindings = bindings + more
    _, times = timed_steps(scene, variant, bindings, image_set, steps)
    rows.append({"config": label, "ms_step": 1e3 * float(np.median(times))})
  base = rows[0]["ms_step"]
  print(f"\n== where a step's time goes ({variant}, batch {batch}, median of {steps} steps): "
        f"cpu_small's speed-ups undone one at a time")
  for r in rows:
    print(f"{r['config']:48s} {r['ms_step']:8.1f} ms  {r['ms_step'] / base:5.2f}x")
  return rows


def train_to_budgets(scene: Path, scene_name: str, variant: str, budgets, image_set, extra,
                     skip_config=None, label: str | None = None, unit: str = "s") -> tuple[list[dict], list[str]]:
  """Trains one run, scoring all test views (PSNR, SSIM, LPIPS) each time its training
  seconds (compilation included, evaluation excluded; unit "s") or its steps (unit "steps")
  pass a budget. Returns (one row per budget, each with steady train rays/s, render rays/s,
  ms per step and compile seconds; the skip messages the run logged)."""
  import jax
  from nerfcast import data as data_lib
  from nerfcast import train as train_lib
  label = label or variant
  _parse_variant(variant, extra)
  config = train_lib.TrainConfig()
  trainer = train_lib.Trainer(scene, train_config=config, data_config=data_lib.DataConfig(image_set=image_set),
                              skip_config=skip_config or train_lib.skips_lib.SkipConfig())
  rows, pending = [], list(budgets)
  train_seconds = first_step = 0.0
  while pending and trainer.step < 10 ** 9:
    t0 = time.perf_counter()
    jax.block_until_ready(trainer.train_step()["loss"])
    dt = time.perf_counter() - t0
    train_seconds += dt
    first_step = first_step or dt  # the compiling step
    if (train_seconds if unit == "s" else trainer.step) >= pending[0]:
      budget = pending.pop(0)
      m = trainer.evaluate(lpips=True)
      rows.append({"scene": scene_name, "variant": label, f"budget_{unit}": budget, "step": trainer.step,
                   "train_seconds": round(train_seconds, 1), **{k: round(v, 4) for k, v in m.items()},
                   "skips": "; ".join(s.split(":")[0] for s in trainer.skips)})
      print(f"{scene_name:9s} {label:22s} {budget:6.0f}{unit} step {trainer.step:6d} "
            f"PSNR {m['psnr']:6.2f} SSIM {m['ssim']:.3f} LPIPS {m.get('lpips', float('nan')):.3f}", flush=True)
  # Steady-state throughput of this very run (compiled by now).
  steady = config.batch_size * (trainer.step - 1) / max(train_seconds - first_step, 1e-9)
  t0 = time.perf_counter()
  trainer.render_test([0])
  render = trainer.data.test.rays["image_ids"][0].size / (time.perf_counter() - t0)
  for row in rows:
    row.update(train_rays_s=round(steady), render_rays_s=round(render), compile_s=round(first_step, 1),
               ms_step=round(1e3 * (train_seconds - first_step) / max(trainer.step - 1, 1), 1))
  print(f"{scene_name:9s} {label:22s} train {steady:8.0f} rays/s (batch {config.batch_size}), render "
        f"{render:8.0f} rays/s, first step (compile) {first_step:.0f} s", flush=True)
  return rows, list(trainer.skips)


def psnr_vs_time(scenes: dict, variants, budgets, image_set, extra, unit: str = "s") -> list[dict]:
  """image_set: None for each scene's own (IMAGE_SET_OF), else that set for every scene.
  unit "steps": budgets are step counts (PSNR per step does not depend on the machine's load)."""
  rows = []
  for scene_name, scene in scenes.items():
    scene_set = image_set if image_set is not None else IMAGE_SET_OF.get(scene_name)
    for variant in variants:
      rows += in_fresh_process(train_to_budgets, scene, scene_name, variant, budgets, scene_set, extra,
                               unit=unit)[0]
  summarize(rows, budgets, unit)
  return rows


# Part 4: (rule, scene it fires on, SkipConfig fields that turn it off, bindings that turn it
# off, the prefix of the skip message it logs). The masks' box rule carries the hull with it
# (no box, no hull), so the hull's own row keeps the box and drops only the hull.
SKIP_RULES = (
    ("diffuse: no cone casting", "diffuse", {"skip_cone_casting_if_diffuse": False}, (), "cast_reflections"),
    ("masks: bounded box + background", "diffuse", {"bounded_box_if_masks": False}, (), "bounded_box"),
    ("masks: empty space (visual hull)", "diffuse", {}, ("DataConfig.hull_resolution = 0",), "empty space"),
    ("lit alike: no embeddings", "diffuse", {"no_embeddings_if_lit_alike": False}, (), "appearance"),
    ("relit_gt: no embeddings", "shiny", {"no_embeddings_if_lit_alike": False}, (), "appearance"),
    ("lit differently: no normal field", "shinyraw", {"no_normal_field_if_lit_differently": False}, (),
     "normal_field"),
)
MAX_RULE_LOSS_DB = 0.3  # issue 12: a rule that loses more at equal time is wrong


def seconds_to_reach(rows: list[dict], psnr: float) -> float | None:
  """Training seconds a run needed to reach `psnr`, linear between its budget points
  (from 0 dB at 0 s); None if it never did."""
  points = [(0.0, 0.0)] + [(r["train_seconds"], r["psnr"]) for r in rows]
  for (t0, p0), (t1, p1) in zip(points, points[1:]):
    if p1 >= psnr:
      return t0 + (t1 - t0) * (psnr - p0) / max(p1 - p0, 1e-9)
  return None


def selected_rules(names) -> tuple:
  """SKIP_RULES whose name holds one of `names` (all of them when names is empty)."""
  rules = tuple(r for r in SKIP_RULES if not names or any(n in r[0] for n in names))
  if not rules:
    raise SystemExit(f"--rules {list(names)} matches no rule of {[r[0] for r in SKIP_RULES]}")
  return rules


def skip_rules(scenes: dict, budgets, extra, seeds=(0,), rules=SKIP_RULES) -> list[dict]:
  """Part 4: every rule on against off, at equal training seconds, per seed (the runs'
  TrainConfig.seed and DataConfig.seed); the table gives the mean over seeds (see the module doc)."""
  from nerfcast import skips as skips_lib
  on_runs, per_seed = {}, {}
  for seed in seeds:
    seeded = [*extra, f"TrainConfig.seed = {seed}", f"DataConfig.seed = {seed}"]
    for rule, scene_name, off_fields, off_bindings, prefix in rules:
      scene_set = IMAGE_SET_OF.get(scene_name)
      if (scene_name, seed) not in on_runs:
        on_runs[scene_name, seed] = in_fresh_process(train_to_budgets, scenes[scene_name], scene_name, "default",
                                                     budgets, scene_set, seeded, label=f"default (rules on) s{seed}")
      on, on_skips = on_runs[scene_name, seed]
      if not any(s.startswith(prefix) for s in on_skips):
        print(f"{rule}: does not fire on {scene_name}; no row")
        continue
      off, off_skips = in_fresh_process(train_to_budgets, scenes[scene_name], scene_name, "default", budgets,
                                        scene_set, [*seeded, *off_bindings],
                                        skip_config=skips_lib.SkipConfig(**off_fields), label=f"off: {rule} s{seed}")
      assert not any(s.startswith(prefix) for s in off_skips), (rule, off_skips)
      reach = seconds_to_reach(on, off[-1]["psnr"])
      per_seed.setdefault((rule, scene_name), []).append({
          "seed": seed, "psnr_on": [r["psnr"] for r in on], "psnr_off": [r["psnr"] for r in off],
          "delta_db": [round(a["psnr"] - b["psnr"], 3) for a, b in zip(on, off)],
          "ms_step_on": on[0]["ms_step"], "ms_step_off": off[0]["ms_step"],
          "seconds_saved": None if reach is None else round(on[-1]["train_seconds"] - reach, 1)})
  table = []
  for (rule, scene_name), runs in per_seed.items():
    deltas = np.mean([r["delta_db"] for r in runs], axis=0)
    saved = [r["seconds_saved"] for r in runs]
    table.append({"rule": rule, "scene": scene_name, "budgets_s": list(budgets), "seeds": [r["seed"] for r in runs],
                  "delta_db": [round(float(d), 2) for d in deltas],
                  "delta_db_spread": [round(float(d), 2) for d in np.ptp([r["delta_db"] for r in runs], axis=0)],
                  "ms_step_on": round(float(np.mean([r["ms_step_on"] for r in runs])), 1),
                  "ms_step_off": round(float(np.mean([r["ms_step_off"] for r in runs])), 1),
                  "seconds_saved": None if None in saved else round(float(np.mean(saved)), 1),
                  "wrong": bool(deltas.min() < -MAX_RULE_LOSS_DB), "runs": runs})
  print(f"\n== skip rules: rule on (default) - rule off, test PSNR at equal training seconds "
        f"({', '.join(f'{b:.0f}' for b in budgets)} s), mean over seeds {list(seeds)}; "
        f"a rule losing > {MAX_RULE_LOSS_DB} dB is wrong")
  print(f"{'rule':34s} {'scene':8s} {'on - off dB':>28s} {'ms/step on/off':>16s} {'s saved':>8s}  verdict")
  for r in table:
    deltas = " ".join(f"{d:+6.2f}" for d in r["delta_db"])
    saved = "never" if r["seconds_saved"] is None else f"{r['seconds_saved']:.0f}"
    verdict = "WRONG: fix or drop" if r["wrong"] else "kept"
    print(f"{r['rule']:34s} {r['scene']:8s} {deltas:>28s} {r['ms_step_on']:7.0f}/{r['ms_step_off']:<7.0f}"
          f" {saved:>8s}  {verdict}")
  print("(s saved: training seconds the rule-on run needed less to reach the rule-off run's PSNR at the "
        "last budget, mean over seeds; never: some seed did not reach it)")
  return table


def summarize(rows, budgets, unit: str = "s") -> None:
  """One table: PSNR per budget per (scene, variant), the target, and full's gain over no_reflections."""
  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
  if unit == "s":
    print(f"\n== time to quality: test PSNR (dB) at training seconds (compile + first step counted; "
          f"persistent compilation cache: {cache or 'off'})")
  else:
    print("\n== test PSNR (dB) at training steps (ms/step is the run's own: equal time is steps x ms/step)")
  head = " ".join(f"{b:>7.0f}s" if unit == "s" else f"{int(b):>8d}" for b in budgets)
  print(f"{'scene':9s} {'variant':22s} {head}  {'compile':>7s}  target")
  by = {}
  for r in rows:
    by.setdefault((r["scene"], r["variant"]), {})[r[f"budget_{unit}"]] = r
  for (scene, variant), cells in by.items():
    vals = " ".join(f"{cells[b]['psnr']:8.2f}" if b in cells else f"{'-':>8s}" for b in budgets)
    target = TARGET_PSNR.get(scene) if unit == "s" else None
    best = max((cells[b]["psnr"] for b in budgets if b in cells and b <= 180), default=float("nan"))
    verdict = "" if target is None else f">= {target:.0f} in 180 s: {'met' if best >= target else 'NOT met'} ({best:.2f})"
    first = next(iter(cells.values()))
    compile_s = first.get("compile_s", float("nan"))
    note = verdict or f"{first.get('ms_step', float('nan'))} ms/step"
    print(f"{scene:9s} {variant:22s} {vals}  {compile_s:6.1f}s  {note}")
  for scene in {s for s, _ in by}:
    full, base = by.get((scene, "full")), by.get((scene, "no_reflections"))
    if full and base:
      gains = " ".join(f"{full[b]['psnr'] - base[b]['psnr']:+8.2f}" if b in full and b in base else f"{'-':>8s}"
                       for b in budgets)
      print(f"{scene:9s} {'full - no_reflections':22s} {gains}  (target on shiny scenes: >= +1 dB from 60 s)")
  print(f"quoted baseline: {CAMP_QUOTED}")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--quick", action="store_true",
                      help="short check: tiny model, 16x16 standard scene, full vs no_reflections, 1 s and 2 s budgets")
  parser.add_argument("--budgets", default="30,60,120,180,300",
                      help="training-second marks, comma-separated (issue 11: 30 / 60 / 120 / 300 s, and 180 s, where the plateau is due)")
  parser.add_argument("--step_marks", default=None, type=_step_marks,
                      help="part 2 at these step counts instead of seconds (e.g. 200,350,500,650): PSNR per "
                           "step, which a loaded machine does not change")
  parser.add_argument("--size", type=int, default=64)
  parser.add_argument("--views", type=int, default=64, help="training views per scene")
  parser.add_argument("--variants", default="full,no_reflections")
  parser.add_argument("--scenes", default="diffuse,shiny")
  parser.add_argument("--image_set", default=None,
                      help="train every scene on this extra_images set (default: raw images, relit_gt for shiny)")
  parser.add_argument("--profile", action="store_true", help="part 3: the step's time by stage (ablation)")
  parser.add_argument("--batch", type=int, default=1024, help="rays per train step in the throughput part")
  parser.add_argument("--steps", type=int, default=10, help="timed train steps in the throughput part")
  parser.add_argument("--skip_throughput", action="store_true")
  parser.add_argument("--skip_rules", action="store_true",
                      help="part 4 only: each skip rule on against off at equal training seconds")
  parser.add_argument("--rule_budgets", default="30,60,90,120", help="part 4's training-second marks")
  parser.add_argument("--rule_seeds", default="0,1", help="part 4's seeds (its table: the mean over them)")
  parser.add_argument("--rules", nargs="*", default=[], help="part 4: only the rules whose name holds one of these")
  parser.add_argument("--throughput_only", action="store_true", help="part 1 only")
  parser.add_argument("--base", default="cpu_small", choices=("cpu_small", "paper"),
                      help="the base config the variants layer on: cpu_small.gin, or paper.gin (Zip-NeRF sizes; "
                           "parts 1 and 3, beside camp_zipnerf's quoted figures)")
  parser.add_argument("--gin_bindings", nargs="*", default=[], help="extra bindings for every run")
  parser.add_argument("--out", default=str(ROOT / "runs" / "bench_nerfcast"),
                      help=f"the bench's folder: rendered scenes (reused) and psnr_vs_time.csv; an existing "
                           f"folder must be an earlier bench's (it holds {MARKER})")
  parser.add_argument("--overwrite", action="store_true",
                      help="write into an existing --out that is not an earlier bench's")
  args = parser.parse_args(argv)
  args.command = list(sys.argv[1:] if argv is None else argv)
  from eval.errors import run_cli
  return run_cli(lambda: _run(args))


def _step_marks(text: str) -> list[int]:
  """'200,350' -> [200, 350] (argparse type: a bad list is a usage error naming the option)."""
  try:
    marks = sorted(int(x) for x in text.split(","))
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected step counts separated by commas, got {text!r}") from None
  if not marks or marks[0] < 1:
    raise argparse.ArgumentTypeError(f"step counts must be >= 1, got {text!r}")
  return marks


def claim_out(out: Path, overwrite: bool, command) -> None:
  """Makes `out` the bench's folder, refusing (InputError) a folder of other files unless overwrite."""
  from eval.atomic import atomic_write_text, check_output_dir
  check_output_dir(out, MARKER, overwrite)
  out.mkdir(parents=True, exist_ok=True)
  # Written first, not last: the folder's scenes are reused by later runs, finished or not.
  atomic_write_text(out / MARKER, json.dumps({"command": list(command)}, indent=1))


def _run(args) -> int:
  budgets = sorted(float(b) for b in args.budgets.split(","))
  size, batch, steps = args.size, args.batch, args.steps
  extra = list(args.gin_bindings)
  BASE_CONFIG[0] = f"{args.base}.gin"
  if args.quick:  # checks the script end to end: tiny model, the standard scene, two variants
    budgets, size, batch, steps = [1.0, 2.0], 16, 256, 3
    args.views = 8
    extra += ["TrainConfig.batch_size = 256"]
    EXTRA_GIN_FILES.append(str(ROOT / "gin_configs/nerfcast/test_tiny.gin"))
    args.scenes, args.variants = "standard", "full,no_reflections"
  variants = args.variants.split(",")
  for v in variants:
    if v not in VARIANT_FILES:
      raise SystemExit(f"unknown variant {v!r}; choose from {sorted(VARIANT_FILES)}")
  out = Path(args.out)
  claim_out(out, args.overwrite, args.command)
  import logging
  logging.basicConfig(level=logging.WARNING)
  import jax
  print(f"devices: {jax.devices()} cpu cores: {os.cpu_count()} (machine may be shared: timings noisy)")
  if args.skip_rules:  # part 4 alone, on the scenes its rules fire on
    rule_budgets = [1.0, 2.0] if args.quick else sorted(float(b) for b in args.rule_budgets.split(","))
    rules = selected_rules(args.rules)
    rule_scenes = make_scenes(out, size, sorted({r[1] for r in rules}), args.views)
    table = skip_rules(rule_scenes, rule_budgets, extra, [int(x) for x in args.rule_seeds.split(",")], rules)
    from eval.atomic import atomic_write_text
    atomic_write_text(out / "skip_rules.json", json.dumps(table, indent=1))
    print(f"\nwrote {out / 'skip_rules.json'}")
    return 0
  scenes = make_scenes(out, size, args.scenes.split(","), args.views)
  first = next(iter(scenes))
  first_set = args.image_set or IMAGE_SET_OF.get(first)
  if not args.skip_throughput:
    throughput(scenes[first], variants, batch, steps, extra, first_set)
  if args.profile:
    profile(scenes[first], variants[0], batch, max(steps, 5), extra, first_set)
  if args.throughput_only:
    return 0
  unit = "s" if args.step_marks is None else "steps"
  if unit == "steps":
    budgets = [1, 2] if args.quick else args.step_marks
  print(f"\n== test PSNR against training {'seconds' if unit == 's' else 'steps'} ({size}x{size}, "
        f"{args.views} training views)")
  rows = psnr_vs_time(scenes, variants, budgets, args.image_set, extra, unit)
  from eval.atomic import atomic_path
  csv_name = "psnr_vs_time.csv" if unit == "s" else "psnr_vs_steps.csv"
  with atomic_path(out / csv_name) as tmp, open(tmp, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
    writer.writeheader()
    writer.writerows(rows)
  print(f"\nwrote {out / csv_name}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
