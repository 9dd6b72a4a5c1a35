"""Relighting quality on the fixed held-out set, beside the baselines the model must beat.

  python bench/bench_relight_quality.py --checkpoint relight/checkpoints/cpu64 \
      [--heldout DIR] [--group-sizes 1 2 4 8] [--steps 1 4 20] [--guidance 1 2] \
      [--change-blur-px 2 3] [--out runs/bench_relight_quality] [--quick] [--prior]

The held-out set (unless --heldout names one) is rendered once by datagen from
gin_configs/datagen/heldout_relight.gin into OUT/heldout: 4 procedural objects of a
seed no training set uses, each also as its mirror copy (4 standard + 4 shiny scenes),
lit by held-out maps (bench/data/heldout_lights) and fresh procedural draws, 9 training
views each with relit_gt, 64 px. Every non-reference training view is relit (the
reference is an input, not a result) and scored against relit_gt with eval's
PSNR/SSIM/LPIPS at the model's resolution, next to
  * identity: the raw inputs (no relighting),
  * colour transfer: each view's foreground matched in per-channel mean/std to the
    reference's foreground (relight.baselines.color_transfer),
  * the VAE ceiling: relit_gt through the model's VAE and back (and, for a model that composes
    its result in pixels, relit_gt's latents composed so: the ceiling of that path),
  * two oracles that read relit_gt (not baselines; they say what limits colour transfer):
    the best per-view affine colour map, and a gain per 8 x 8 pixel block,
and the model relighting groups of N = 1, 2, 4, 8 views jointly (each group is the
reference plus N views; parameters do not depend on N). A group is relit as if its views were
all the model had: a model conditioned on the reference lookup gets the lookup on the hull of
the group's own masks, printed beside it as "reference lookup, group hulls" (--scene-hull: the
hull of all the scene's views at every N, the "reference lookup (no model)" row). Then the sampler steps and
guidance scales at the largest N with their seconds (error against run time), and with
--change-blur-px the largest N with each view's change over its conditioning image low-passed
inside the mask (relight.conditioning.low_passed_change) by each sigma. With --prior, the
path of relight.cli --prior as launch.demo runs it: each scene's raw views reconstructed with
appearance embeddings (fitted once into OUT/priors), its renders of the training views under the
reference's light guiding the lookup on the scene's hull, and the model relighting groups of the
largest N on it ("reference lookup + prior", "model + prior"), beside the model on the scene-hull
lookup without it ("model (scene hull)").
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HELDOUT_GIN = ROOT / "gin_configs" / "datagen" / "heldout_relight.gin"
HELDOUT_LIGHTS = ROOT / "bench" / "data" / "heldout_lights"


BENCH_MARKERS = ("bench_relight_quality.json", "results.md")  # written first; results.md: folders from before

def render_heldout(out: Path) -> Path:
  """The held-out dataset folder (rendered once; datagen resumes a partial one)."""
  if (out / "manifest.json").exists():
    return out
  os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
  from datagen import cli as datagen_cli
  lights = f'SceneConfig.lights = ("studio", "overcast", "low_key", "sunsky", "{HELDOUT_LIGHTS}")'
  code = datagen_cli.main(["dataset", "--gin_file", str(HELDOUT_GIN), "--gin_param", lights, "--out", str(out)])
  if code:
    raise SystemExit(f"bench: rendering the held-out set into {out} failed")
  return out


def load_heldout(dataset: Path, image_size: int, lookup_context: bool = False) -> list[dict]:
  """Per scene: inputs, targets [V, S, S, 3] in [-1, 1], masks [V, S, S], cameras, reference, class,
  and the reference lookup [V, S, S, 3] (relight.lookup: a baseline, and what a model trained on it
  is conditioned on)."""
  from eval.scene import load_scene
  from relight import data as data_lib
  scenes = []
  for path in data_lib.dataset_scene_paths(dataset):
    arrays = data_lib.load_scene_arrays(path, image_size, reference_lookup=True, lookup_context=lookup_context)
    scene = load_scene(path, check_files=False)
    scenes.append({"name": path.name, "root": path, "class": scene.material_class, "inputs": arrays.inputs,
                   "targets": arrays.targets, "c2w": arrays.camera_to_world, "K": arrays.intrinsics,
                   "ref": arrays.reference_index, "masks": arrays.masks, "lookup": arrays.lookup})
  return scenes


def score(preds: list[np.ndarray], scenes: list[dict]) -> dict:
  """Mean metrics over every non-reference view of every scene; preds [V, S, S, 3] in [-1, 1]."""
  from eval import metrics
  from relight.heldout import to_unit
  rows = {"psnr": [], "ssim": [], "lpips": [], "class": []}
  for pred, s in zip(preds, scenes):
    keep = np.arange(len(pred)) != s["ref"]
    m = metrics.image_metrics(to_unit(pred[keep]), to_unit(s["targets"][keep]), lpips=True)
    for k in ("psnr", "ssim", "lpips"):
      rows[k] += list(m[k])
    rows["class"] += [s["class"]] * int(keep.sum())
  cls = np.array(rows["class"])
  out = {k: float(np.mean(rows[k])) for k in ("psnr", "ssim", "lpips")}
  for c in ("standard", "shiny"):
    out[f"psnr_{c}"] = float(np.mean(np.array(rows["psnr"])[cls == c])) if np.any(cls == c) else float("nan")
  return out


def vae_round_trip(model, scenes: list[dict]) -> list[np.ndarray]:
  import jax.numpy as jnp
  from relight import vae as vae_lib
  out = []
  for s in scenes:
    mean, _ = vae_lib.encode_jit(model.vae, jnp.asarray(s["targets"]))
    out.append(np.clip(np.asarray(vae_lib.decode_jit(model.vae, mean)), -1, 1))
  return out


def composed_ceiling(model, scenes: list[dict], conditioning_inputs: list[np.ndarray]) -> list[np.ndarray]:
  """The best a model composing in pixels can give: its conditioning images plus the decoded
  change from their latents to relit_gt's (relight.conditioning.compose with z = E(gt) - E(cond))."""
  import jax.numpy as jnp
  from relight import conditioning
  out = []
  for s, cond_images in zip(scenes, conditioning_inputs):
    cond_images = jnp.asarray(cond_images, jnp.float32)[None]
    targets = jnp.asarray(s["targets"], jnp.float32)[None]
    z_gt = conditioning.encode_latents(model.vae, targets, model.latent_scale)
    z_cond = conditioning.encode_latents(model.vae, cond_images, model.latent_scale)
    out.append(np.asarray(conditioning.compose(model.vae, z_gt - z_cond, z_cond, cond_images, model.latent_scale,
                                               residual=True, pixel_residual=True))[0])
  return out


def group_lookups(scenes, group_size: int, context: bool = False) -> list[np.ndarray]:
  """Per scene [V, S, S, 3]: each view looked up with its group only, on the hull of the group's
  masks (relight.lookup.group_lookups): what the model relighting that group is given. A group of
  every view is the scene itself: its lookup is the scene's, s["lookup"], already made."""
  from relight import lookup as lookup_lib
  return [s["lookup"] if group_size >= len(s["inputs"]) else
          lookup_lib.group_lookups(s["root"], s["inputs"], s["masks"], s["ref"], group_size, context=context)
          for s in scenes]


def fit_priors(folder: Path, scene_paths) -> float | None:
  """Each held-out scene's prior (launch.prior), fitted once into folder/<scene>/ as launch.demo
  fits its baseline (its steps and batch). Run before this process starts JAX: the steps are
  subprocesses. Returns the seconds the fits took (recorded in folder/<scene>/seconds.json when
  made, so a rerun reports them too; None where a fit has no record)."""
  from eval.atomic import atomic_write_text
  from launch import demo, prior as prior_lib
  from launch.steps import python_module
  total = 0.0
  for path in scene_paths:
    job = folder / path.name
    run = job / "run"
    job.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ran, _ = prior_lib.fit_prior(job, python_module(
        "nerfcast.train", "--scene", path, "--out", run, "--no_progress", "--gin_configs",
        ROOT / "gin_configs/nerfcast/cpu_small.gin", ROOT / f"gin_configs/nerfcast/{prior_lib.VARIANT}.gin",
        "--gin_bindings", f"TrainConfig.max_steps = {demo.STEPS}", f"TrainConfig.batch_size = {demo.BATCH_SIZE}",
        "TrainConfig.eval_at_end = False"), run, path)
    record = job / "seconds.json"
    if ran:
      atomic_write_text(record, json.dumps({"seconds": time.perf_counter() - t0}))
    total = total + float(json.loads(record.read_text())["seconds"]) if record.exists() and total is not None else None
  return total


def read_prior_images(folder: Path, scene: dict, image_size: int) -> np.ndarray:
  """A held-out scene's prior (fit_priors) at the model's size: [V, S, S, 3] in [0, 1]."""
  from eval.scene import load_scene
  from launch import prior as prior_lib
  from relight import cli as relight_cli
  from relight import data as data_lib
  frames = load_scene(scene["root"], check_files=False).frames_in("train")
  images = relight_cli.read_prior(folder / scene["name"] / "run" / "render" / prior_lib.TRAINING_VIEWS,
                                  [f.name for f in frames], frames[0].intrinsics.width, frames[0].intrinsics.height)
  return data_lib.box_downsample(images, image_size)


def relight_all(model, scenes, group_size, steps, guidance, sampler,
                change_blur_px=None, lookups=None) -> tuple[list[np.ndarray], float]:
  """lookups: per scene, the conditioning lookups (None: the scene-hull ones, s["lookup"])."""
  from relight import cli as relight_cli
  preds, t0 = [], time.perf_counter()
  for i, s in enumerate(scenes):
    relit = relight_cli.relight_views(model, s["inputs"], s["c2w"], s["K"], s["ref"], group_size,
                                      steps=steps, guidance=guidance, sampler=sampler, masks=s["masks"],
                                      change_blur_px=change_blur_px,
                                      lookup=s["lookup"] if lookups is None else lookups[i])
    pred = s["inputs"].copy()  # the reference keeps its pixels (and is not scored)
    for v, img in relit.items():
      pred[v] = img
    preds.append(pred)
  return preds, time.perf_counter() - t0


def main(argv=None) -> int:
  from eval.errors import float_at_least
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True, help="relight export or training run")
  p.add_argument("--heldout", type=Path, default=None, help="held-out dataset (default: render it into OUT/heldout)")
  p.add_argument("--group-sizes", type=int, nargs="+", default=[1, 2, 4, 8],
                 help="N: views relit jointly with the reference")
  p.add_argument("--steps", type=int, nargs="+", default=None, help="sampler steps (default: the checkpoint's)")
  p.add_argument("--guidance", type=float, nargs="+", default=None, help="CFG scales (default: the checkpoint's)")
  p.add_argument("--sampler", default="ddim", choices=("ddim", "dpmpp2m"))
  p.add_argument("--change-blur-px", type=float_at_least(0), nargs="+", default=[],
                 help="also score N = max with each view's change low-passed by these sigmas (pixels)")
  p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_relight_quality")
  p.add_argument("--scene-hull", action="store_true",
                 help="every group's lookup reads the hull of all the scene's views (default: of the group's own)")
  p.add_argument("--quick", action="store_true", help="N = 1 and 8 only, the default steps only")
  p.add_argument("--prior", action="store_true",
                 help="also the rows guided by a prior (relight.cli --prior): each held-out scene's raw views "
                      "reconstructed with appearance embeddings as launch.demo does (OUT/priors, fitted once, "
                      "about 2-3 min a scene on 2 cores), rendered at its training views")
  p.add_argument("--overwrite", action="store_true", help="write into an existing --out that is not this bench's folder")
  a = p.parse_args(argv)
  # New, empty, or this bench's own folder (its rendered held-out set is reused): never someone else's files.
  from eval.atomic import claim_output_dir
  from eval.errors import run_cli
  def claim():
    claim_output_dir(a.out, BENCH_MARKERS, a.overwrite, {"command": "bench_relight_quality"})
  if run_cli(claim):
    return 2
  heldout = a.heldout or render_heldout(a.out / "heldout")
  no_lookup = f"error: {a.checkpoint}: --prior guides the reference lookup; this model does not read one"
  if a.prior:
    from relight import data as data_lib
    record = Path(a.checkpoint) / "relight_export.json"  # an export's record, read before minutes of fitting
    if record.is_file() and not json.loads(record.read_text()).get("reference_lookup_inputs"):
      print(no_lookup, file=sys.stderr)
      return 2
    prior_seconds = fit_priors(a.out / "priors", data_lib.dataset_scene_paths(heldout))
  from relight import cli as relight_cli
  from relight import baselines
  from relight.heldout import to_unit
  model = relight_cli.load_model(a.checkpoint)
  if a.prior and not model.record.get("reference_lookup_inputs"):  # a training run's record
    print(no_lookup, file=sys.stderr)
    return 2
  default_steps, default_guidance = relight_cli.inference_defaults(model)
  steps_list = a.steps or [default_steps]
  guidance_list = a.guidance or [default_guidance]
  if a.quick:
    a.group_sizes, steps_list, guidance_list = sorted({1, max(a.group_sizes)}), steps_list[:1], guidance_list[:1]
  t0 = time.perf_counter()
  context = bool(model.record.get("lookup_context_inputs"))  # the lookup's parts are conditioning too
  scenes = load_heldout(heldout, model.image_size, context)
  lookup_seconds = time.perf_counter() - t0  # loading, the hulls and the lookups
  rows = []

  def add(name, n, steps, guidance, preds, seconds):
    rows.append(dict(method=name, N=n, steps=steps, guidance=guidance, seconds=seconds, **score(preds, scenes)))
    r = rows[-1]
    print(f"  {name:28s} N={n!s:>2} steps={steps!s:>3} w={guidance!s:>4}: PSNR {r['psnr']:.2f} "
          f"SSIM {r['ssim']:.3f} LPIPS {r['lpips']:.3f} ({seconds:.1f} s)", flush=True)

  add("identity (no relighting)", "-", "-", "-", [s["inputs"] for s in scenes], 0.0)
  t0 = time.perf_counter()
  transfer = [baselines.color_transfer(to_unit(s["inputs"]), s["masks"], s["ref"]) * 2 - 1 for s in scenes]
  add("colour transfer", "-", "-", "-", transfer, time.perf_counter() - t0)
  add("reference lookup (no model)", "-", "-", "-", [s["lookup"][..., :3] for s in scenes], lookup_seconds)
  t0 = time.perf_counter()
  add("VAE ceiling (relit_gt round trip)", "-", "-", "-", vae_round_trip(model, scenes), time.perf_counter() - t0)
  if model.record.get("pixel_residual"):
    t0 = time.perf_counter()
    add("ceiling: relit_gt composed in px", "-", "-", "-", composed_ceiling(
        model, scenes, [s["lookup"][..., :3] for s in scenes] if model.record.get("reference_lookup_inputs")
        else transfer if model.record.get("color_transfer_inputs") else [s["inputs"] for s in scenes]),
        time.perf_counter() - t0)
  # Oracles read relit_gt: how much of colour transfer's error is global colour, how much shading.
  add("oracle: affine colour from gt", "-", "-", "-",
      [baselines.oracle_affine(to_unit(t), to_unit(s["targets"]), s["masks"]) * 2 - 1
       for t, s in zip(transfer, scenes)], 0.0)
  add("oracle: 8 px gain from gt", "-", "-", "-",
      [baselines.oracle_gain(to_unit(t), to_unit(s["targets"]), s["masks"], 8) * 2 - 1
       for t, s in zip(transfer, scenes)], 0.0)
  # Each group of N views is relit as if they were all the model had: its lookup reads the hull
  # of the group's masks alone (--scene-hull: every view's, the same at every N).
  uses_lookup = bool(model.record.get("reference_lookup_inputs"))
  lookups = {}
  for n in a.group_sizes:
    if uses_lookup and not a.scene_hull:
      t0 = time.perf_counter()
      lookups[n] = group_lookups(scenes, n + 1, context)
      # A group of every view reuses the scene lookups: their cost is the scene row's.
      whole = all(n + 1 >= len(s["inputs"]) for s in scenes)
      add("reference lookup, group hulls", n, "-", "-", [x[..., :3] for x in lookups[n]],
          lookup_seconds if whole else time.perf_counter() - t0)
    preds, seconds = relight_all(model, scenes, n + 1, steps_list[0], guidance_list[0], a.sampler,
                                 lookups=lookups.get(n))
    add("model", n, steps_list[0], guidance_list[0], preds, seconds)
  n = max(a.group_sizes)
  for steps in steps_list:
    for guidance in guidance_list:
      if (steps, guidance) != (steps_list[0], guidance_list[0]):
        preds, seconds = relight_all(model, scenes, n + 1, steps, guidance, a.sampler, lookups=lookups.get(n))
        add("model", n, steps, guidance, preds, seconds)
  for sigma in a.change_blur_px:
    preds, seconds = relight_all(model, scenes, n + 1, steps_list[0], guidance_list[0], a.sampler, sigma,
                                 lookups=lookups.get(n))
    add(f"model, change low-passed {sigma:g} px", n, steps_list[0], guidance_list[0], preds, seconds)

  if a.prior:
    # The CLI's path (relight.cli --prior): every view looked up on the scene's hull, guided by the
    # prior, then relit in groups of N + 1 with the reference.
    from relight import lookup as lookup_lib
    t0 = time.perf_counter()
    guided = []
    for s in scenes:
      guide = read_prior_images(a.out / "priors", s, model.image_size)
      guided.append(lookup_lib.scene_lookup(s["root"], s["inputs"], s["masks"], s["ref"], context=context,
                                            guide_images=guide))
    # Its seconds include the priors' fits (the reconstructions), not only the lookups.
    if prior_seconds is None:
      print("  (some priors were fitted without a record of their seconds: the row counts the lookups only)")
    add("reference lookup + prior (scene hull)", "-", "-", "-", [x[..., :3] for x in guided],
        (prior_seconds or 0.0) + time.perf_counter() - t0)
    preds, seconds = relight_all(model, scenes, n + 1, steps_list[0], guidance_list[0], a.sampler, lookups=guided)
    add("model + prior (scene hull)", n, steps_list[0], guidance_list[0], preds, seconds)
    # The same path without the prior, for the comparison (a group of every view already is it).
    if not a.scene_hull and not all(n + 1 >= len(s["inputs"]) for s in scenes):
      preds, seconds = relight_all(model, scenes, n + 1, steps_list[0], guidance_list[0], a.sampler)
      add("model (scene hull)", n, steps_list[0], guidance_list[0], preds, seconds)

  by_method = {r["method"]: r for r in rows}
  ident, transfer_row = by_method["identity (no relighting)"], by_method["colour transfer"]
  print(f"\n== relit non-reference views vs relit_gt: {heldout} ({len(scenes)} scenes: "
        f"{sum(s['class'] == 'standard' for s in scenes)} standard, {sum(s['class'] == 'shiny' for s in scenes)} shiny; "
        f"{model.image_size} px; checkpoint {a.checkpoint}, sampler {a.sampler})")
  header = (f"| {'method':34s} | {'N':>2s} | {'steps':>5s} | {'w':>4s} | {'PSNR':>6s} | {'SSIM':>5s} | {'LPIPS':>5s} "
            f"| {'PSNR std.':>9s} | {'PSNR shiny':>10s} | {'seconds':>7s} |")
  lines = [header, "|" + "|".join("-" * (len(c) + 0) for c in header.split("|")[1:-1]) + "|"]
  for r in rows:
    lines.append(f"| {r['method']:34s} | {r['N']!s:>2s} | {r['steps']!s:>5s} | {r['guidance']!s:>4s} | {r['psnr']:6.2f} "
                 f"| {r['ssim']:5.3f} | {r['lpips']:5.3f} | {r['psnr_standard']:9.2f} | {r['psnr_shiny']:10.2f} "
                 f"| {r['seconds']:7.1f} |")
  print("\n".join(lines))
  best = max((r for r in rows if r["method"].startswith("model")), key=lambda r: r["psnr"])
  # The lookup the best row was conditioned on: its group hulls' at its N, or the scene hull's.
  lookup_row = by_method["reference lookup + prior (scene hull)"] if best["method"] == "model + prior (scene hull)" \
      else next((r for r in rows if r["method"] == "reference lookup, group hulls" and r["N"] == best["N"]),
                by_method["reference lookup (no model)"])
  vae = by_method["VAE ceiling (relit_gt round trip)"]
  checks = [
      (f"PSNR >= 20 dB ({best['psnr']:.2f})", best["psnr"] >= 20),
      (f"PSNR >= colour transfer + 3 dB ({transfer_row['psnr'] + 3:.2f})", best["psnr"] >= transfer_row["psnr"] + 3),
      ("SSIM above both baselines", best["ssim"] > max(ident["ssim"], transfer_row["ssim"])),
      ("LPIPS below both baselines", best["lpips"] < min(ident["lpips"], transfer_row["lpips"])),
      (f"VAE round trip >= 28 dB ({vae['psnr']:.2f})", vae["psnr"] >= 28),
      (f"PSNR above the reference lookup it is conditioned on ({lookup_row['psnr']:.2f})",
       best["psnr"] > lookup_row["psnr"]),
  ]
  by_n = {r["N"]: r["psnr"] for r in rows if r["method"] == "model" and r["steps"] == steps_list[0]
          and r["guidance"] == guidance_list[0]}
  if len(by_n) > 1:
    checks.append((f"N = {max(by_n)} beats N = {min(by_n)} ({by_n[max(by_n)]:.2f} vs {by_n[min(by_n)]:.2f})",
                   by_n[max(by_n)] > by_n[min(by_n)]))
  print("\ntargets (best model row: %s, N=%s steps=%s w=%s):" % (best["method"], best["N"], best["steps"], best["guidance"]))
  for text, ok in checks:
    print(f"  [{'x' if ok else ' '}] {text}")
  from eval.atomic import atomic_write_text
  a.out.mkdir(parents=True, exist_ok=True)
  atomic_write_text(a.out / "results.json", json.dumps({"heldout": str(heldout), "checkpoint": str(a.checkpoint),
                                                        "rows": rows, "checks": checks}, indent=1))
  atomic_write_text(a.out / "results.md", "\n".join(lines) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
