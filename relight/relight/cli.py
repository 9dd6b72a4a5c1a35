"""Command line of the relighting model.

  python -m relight.cli relight --checkpoint CKPT --scene IN --out OUT
      [--reference K] [--group-size N] [--steps S] [--guidance W] [--sampler ddim|dpmpp2m]
    Relights the training images of scene folder IN to look lit like training
    frame K (default: the scene's reference) and writes scene folder OUT (same
    format: train images replaced by the harmonized ones, their illumination
    ids set to the reference's; test frames, masks and poses kept). Any N:
    sets larger than the group size (default: the model's last training N) are
    relit in groups that all include the reference. Scenes already lit alike
    (one illumination id, or the measured consistency test) are copied
    unchanged, and the CLI says so. --prior DIR: a quick reconstruction's renders of the
    training views under the reference's light (DIR/<frame name>.png, nerfcast.render_cli
    --training_views' train_preds/), the lookup's albedo guide at every pixel
    (relight.lookup.PRIOR_CHROMA_SIGMA); launch.demo passes its raw + appearance run's.
  python -m relight.cli export --run RUN --out CKPT
    Writes an inference checkpoint (EMA weights of both models + record) from a
    training run: what the README demo ships (a few MB).
  python -m relight.cli size [--config paper|tiny] [--target v5p:4x4x4 | --devices 8] [--fsdp 1]
      [--frames N] [--remat] [--unet-fields JSON] --out REPORT.json
    Paper-size sizing (see relight.sizing): the TPU compiler's figures for a TPU slice, or
    the CPU compiler's for a simulated CPU mesh.

CKPT is a training run folder (its latest checkpoint) or an export folder.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eval import imageio
from eval.atomic import atomic_dir, atomic_write_text, check_output_dir, check_output_file
from eval.errors import InputError, float_at_least, int_at_least, run_cli
from eval.scene import load_scene, load_split, save_scene
from relight import conditioning
from relight import data as data_lib
from relight import export as export_lib
from relight import schedule as schedule_lib
from relight import train as train_lib
from relight import unet as unet_lib
from relight import vae as vae_lib

EXPORT_FILE = export_lib.EXPORT_FILE
RELIGHT_MARKER = "relight_complete.json"  # written last into a relit scene folder


# ----------------------------------------------------------------------------- checkpoints


@dataclasses.dataclass
class LoadedModel:
  unet: nnx.Module
  vae: nnx.Module
  latent_scale: float
  image_size: int
  frames: int
  record: dict


def _read_run(run: Path):
  from relight.checkpoint import Checkpointer
  if not (run / "checkpoints").is_dir():  # the Checkpointer would create it
    raise InputError(run, "not a training run (no checkpoints/ folder)")
  ckpt = Checkpointer(run / "checkpoints", save_every=1, use_async=False)
  step = ckpt.latest_step()
  if step is None:
    raise InputError(run, "training run has no checkpoint")
  state, record = ckpt.restore_host(step)
  ckpt.close()
  return {"unet": state["unet"]["ema"], "vae": state["vae"]["ema"]}, record


def export(run, out, *, steps: int | None = None, guidance: float | None = None,
           change_blur_px: float | None = None, overwrite: bool = False) -> Path:
  """Inference checkpoint (EMA weights + record) of a training run's latest step.

  The record (EXPORT_FILE) is written last: it marks a finished export, which a
  rerun may replace; any other existing `out` is refused unless overwrite.
  steps, guidance, change_blur_px: the sampler settings and the low-pass of the relit views'
  change the export was validated with; recorded as the record's "inference" entry, the CLI's
  defaults.
  """
  check_output_dir(out, EXPORT_FILE, overwrite)
  # A rerun replaces the whole folder (atomic_dir): what else was kept beside an earlier export
  # (the shipped checkpoint's logs and its earlier runs' folders) would go with it.
  others = sorted(p.name for p in Path(out).iterdir() if p.name not in (EXPORT_FILE, export_lib.PARAMS_FILE)) \
      if Path(out).is_dir() else []
  if others and not overwrite:
    raise InputError(out, f"holds files besides an export ({', '.join(others[:5])}{', ...' if len(others) > 5 else ''}),"
                          " which a new export would delete: export to another folder and copy its "
                          f"{export_lib.PARAMS_FILE} and {EXPORT_FILE} in, or pass --overwrite to replace the folder")
  params, record = _read_run(Path(run))
  if record.get("latent_scale") is None:
    raise InputError(run, "run has not reached a denoiser stage (no latent scale yet)")
  if steps is not None or guidance is not None or change_blur_px is not None:
    inference = {"steps": 20 if steps is None else int(steps),
                 "guidance": 3.0 if guidance is None else float(guidance)}
    if change_blur_px is not None:
      inference["change_blur_px"] = _check_change_blur(change_blur_px, "change_blur_px")
    record = dict(record, inference=inference)
  with atomic_dir(out, EXPORT_FILE, record, overwrite=overwrite) as tmp:
    export_lib.write_params(tmp / export_lib.PARAMS_FILE, params)
  return Path(out)


def load_model(checkpoint) -> LoadedModel:
  checkpoint = Path(checkpoint)
  if export_lib.is_export(checkpoint):
    record, params = export_lib.read(checkpoint)
  elif (checkpoint / "checkpoints").is_dir():
    raw, record = _read_run(checkpoint)
    params = {"unet": export_lib.flat(raw["unet"]), "vae": export_lib.flat(raw["vae"])}
  else:
    raise InputError(checkpoint, f"neither an export ({EXPORT_FILE}) nor a training run (checkpoints/)")
  if record.get("latent_scale") is None:
    raise InputError(checkpoint, "checkpoint has no latent scale (VAE stage only)")
  _check_change_blur((record.get("inference") or {}).get("change_blur_px", 0.0), checkpoint)
  unet_cfg, vae_cfg = export_lib.model_configs(record, checkpoint / EXPORT_FILE)
  models = []
  for name, make in (("unet", lambda: unet_lib.MultiviewUNet(unet_cfg, rngs=nnx.Rngs(0))),
                     ("vae", lambda: vae_lib.KLAutoencoder(vae_cfg, rngs=nnx.Rngs(0)))):
    graph, template, rest = nnx.split(nnx.eval_shape(make), nnx.Param, ...)
    models.append(nnx.merge(graph, export_lib.unflat(nnx.to_pure_dict(template), params[name], checkpoint), rest))
  return LoadedModel(models[0], models[1], float(record["latent_scale"]), int(record["image_size"]),
                     int(record.get("frames", 8)), record)


def inference_defaults(model: LoadedModel) -> tuple[int, float]:
  """(sampler steps, guidance scale) the checkpoint was validated with: its record's
  "inference" entry (written when it was exported and scored on the held-out set),
  else 20 steps at guidance 3 (the paper's sampler settings)."""
  chosen = model.record.get("inference") or {}
  return int(chosen.get("steps", 20)), float(chosen.get("guidance", 3.0))


def change_blur_default(model: LoadedModel) -> float:
  """The Gaussian sigma in pixels, at the model's resolution, that its relit views' change is
  low-passed by (conditioning.low_passed_change): the record's "inference" entry's
  "change_blur_px", chosen on training scenes when it was exported; 0 (none) if absent."""
  return float((model.record.get("inference") or {}).get("change_blur_px", 0.0))


def _check_change_blur(sigma, where) -> float:
  if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not np.isfinite(sigma) or sigma < 0:
    raise InputError(where, f"change_blur_px={sigma!r}: expected a finite number of pixels >= 0")
  return float(sigma)


# ----------------------------------------------------------------------------- relighting


def relight_groups(num_views: int, reference: int, group_size: int) -> list[list[int]]:
  """Groups of view indices, each [reference, ...up to group_size - 1 others]; every
  non-reference view in exactly one group. The last group is padded with views
  of its own (their duplicate outputs are dropped) so all groups share one shape."""
  if group_size < 2:
    raise ValueError(f"group size must be >= 2 (the reference plus one view), got {group_size}")
  others = [v for v in range(num_views) if v != reference]
  chunks = [others[i:i + group_size - 1] for i in range(0, len(others), group_size - 1)]
  return [[reference] + c for c in chunks]


def measured_lit_alike(images: np.ndarray, masks: np.ndarray | None, *, chroma_tol: float = 0.01,
                       log_brightness_tol: float = 0.1) -> tuple[bool, dict]:
  """A conservative consistency test on image statistics (linear RGB [N, H, W, 3]).

  Lit alike when the foreground's mean chromaticity and log mean brightness
  agree across views within the tolerances. Views of one object under one
  light can still differ more than this (so it may relight needlessly); it
  does not call differently coloured or exposed lighting alike.
  """
  w = np.ones(images.shape[:3], np.float64) if masks is None else masks.astype(np.float64)
  wsum = np.maximum(w.sum(axis=(1, 2)), 1e-8)
  mean_rgb = (images * w[..., None]).sum(axis=(1, 2)) / wsum[:, None]
  total = np.maximum(mean_rgb.sum(-1), 1e-8)
  chroma = mean_rgb / total[:, None]
  log_b = np.log(total)
  stats = {"chroma_spread": float((chroma.max(0) - chroma.min(0)).max()),
           "log_brightness_spread": float(log_b.max() - log_b.min())}
  alike = stats["chroma_spread"] <= chroma_tol and stats["log_brightness_spread"] <= log_brightness_tol
  return alike, stats


def skip_reason(scene, split) -> str | None:
  """Why relighting is skipped (the training frames are lit alike already), or None.

  split: the scene's training split in linear RGB. Known ids decide: one id on every
  frame is lit alike, several ids are not. Where any id is unknown (None, e.g. a
  NeRF-synthetic import without per-frame ids) the measured consistency test decides.
  """
  ids = split.illumination_ids
  if scene.lit_alike():
    return f"all {len(ids)} training frames carry illumination id {ids[0]!r}"
  if None not in ids:
    return None
  alike, stats = measured_lit_alike(split.images, split.masks)
  return f"measured consistency test passed ({stats})" if alike else None


def _relight_group(model: LoadedModel, inputs, c2w, intrinsics, *, steps, guidance, sampler, rng):
  """inputs [N, S, S, 3 K] in [-1, 1] (view 0 the reference; K images a view,
  conditioning.build) -> relit [N, S, S, 3] in [-1, 1]."""
  relit = conditioning.relit_images(model.unet, model.vae, model.latent_scale, inputs[None], c2w[None],
                                    intrinsics[None], steps=steps, guidance=guidance, sampler=sampler,
                                    rng=rng, schedule=schedule_lib.NoiseSchedule(),
                                    residual=bool(model.record.get("residual_latents")),
                                    pixel_residual=bool(model.record.get("pixel_residual")))
  return np.asarray(relit[0])


def relight_views(model: LoadedModel, inputs, camera_to_world, intrinsics, reference: int, group_size: int,
                  *, steps, guidance, sampler, seed=0, progress=False, masks=None,
                  change_blur_px=None, lookup=None) -> dict:
  """Relights every view of one scene at the model's resolution in groups with the reference.

  inputs [V, S, S, 3] in [-1, 1], camera_to_world [V, 4, 4], intrinsics [V, 3, 3] (pixels of S),
  masks [V, S, S] foreground coverage or None (all foreground): a model trained on
  colour-transferred inputs (its record's "color_transfer_inputs") gets them so here too.
  lookup [V, S, S, 3] in [-1, 1]: the views' reference lookup (relight.lookup.scene_lookup), what
  a model trained on it (its record's "reference_lookup_inputs") is conditioned on; such a model
  needs it ([V, S, S, 12], its context parts too, for one with "lookup_context_inputs").
  change_blur_px: sigma of the low-pass of each view's change over its conditioning image inside
  the mask (conditioning.low_passed_change); None takes the checkpoint's (change_blur_default).
  Returns {view: relit [S, S, 3] in [-1, 1]} for every view but the reference.
  """
  groups = relight_groups(len(inputs), reference, group_size)
  sigma = change_blur_default(model) if change_blur_px is None else _check_change_blur(change_blur_px, "change_blur_px")
  masks = np.ones(inputs.shape[:3], np.float32) if masks is None else masks
  if model.record.get("reference_lookup_inputs"):
    if lookup is None:
      raise ValueError("this model is conditioned on the reference lookup: pass lookup (relight.lookup.scene_lookup)")
    inputs = np.asarray(lookup, np.float32)
    from relight import lookup as lookup_lib
    channels = lookup_lib.lookup_channels(bool(model.record.get("lookup_context_inputs")))
    if inputs.shape[-1] != channels:
      raise ValueError(f"this model reads {channels} lookup channels, lookup has {inputs.shape[-1]} "
                       "(relight.lookup.scene_lookup's context)")
  elif model.record.get("color_transfer_inputs"):
    inputs = data_lib.color_transferred(inputs, masks, reference)
  relit = {}
  from tqdm import tqdm
  rng = jax.random.key(seed)
  for g, group in enumerate(tqdm(groups, desc="relight groups", disable=not progress)):
    padded = group + [group[1 + k % (len(group) - 1)] for k in range(group_size - len(group))] \
        if len(group) > 1 else group
    out = _relight_group(model, inputs[padded], camera_to_world[padded], intrinsics[padded],
                         steps=steps, guidance=guidance, sampler=sampler, rng=jax.random.fold_in(rng, g))
    for k, v in enumerate(group[1:], start=1):
      relit[v] = np.clip(np.asarray(conditioning.low_passed_change(out[k], inputs[v][..., :3], masks[v], sigma)),
                         -1.0, 1.0) if sigma > 0 else out[k]
  return relit


def read_prior(prior_dir, names, width: int, height: int) -> np.ndarray:
  """The prior's images of the training frames `names` (prior_dir/<name>.png, sRGB, each
  width x height like the scene's) -> [V, height, width, 3] in [0, 1]. A missing, unreadable,
  wrongly sized or non-finite image is an InputError naming it."""
  prior_dir = Path(prior_dir)
  if not prior_dir.is_dir():
    raise InputError(prior_dir, "--prior is not a folder (nerfcast.render_cli --training_views writes train_preds/)")
  images = []
  for name in names:
    path = prior_dir / f"{name}.png"
    if not path.is_file():
      raise InputError(path, f"missing: --prior needs one image per training frame ({len(names)})")
    image = imageio.read_image(path)
    if image.shape[:2] != (height, width) or image.shape[2] < 3:
      raise InputError(path, f"{image.shape[1]}x{image.shape[0]}x{image.shape[2]}: the scene's training "
                             f"images are {width}x{height} RGB")
    if not np.isfinite(image).all():
      raise InputError(path, "non-finite pixels")
    images.append(np.clip(image[..., :3], 0.0, 1.0))
  return np.stack(images)


def relight_scene(checkpoint, scene_dir, out_dir, *, reference=None, group_size=None, steps=None,
                  guidance=None, sampler="ddim", seed=0, progress=True, log=print,
                  overwrite=False, change_blur_px=None, prior=None) -> dict:
  """Relights scene_dir into out_dir (see module doc). Returns a summary dict.

  steps, guidance, change_blur_px: None takes the checkpoint's validated settings
  (inference_defaults, change_blur_default). prior: a folder of the training views rendered
  under the reference's light (read_prior), the lookup's albedo guide; needs a model conditioned
  on the lookup.
  """
  scene = load_scene(scene_dir)
  train_frames = scene.frames_in("train")
  ref = scene.reference_index if reference is None else int(reference)
  if not 0 <= ref < len(train_frames):
    raise InputError(scene.root, f"--reference {ref} out of range (scene has {len(train_frames)} training frames)")
  split = load_split(scene, "train", color_space="linear")
  # Before anything is decided or loaded: a bad prior is said first.
  prior_images = None if prior is None else read_prior(prior, [f.name for f in train_frames], split.width,
                                                       split.height)
  reason = skip_reason(scene, split)
  if reason:
    log(f"relight: skipped: inputs already lit alike: {reason}; copying {scene.root} to {out_dir}")
    with atomic_dir(out_dir, RELIGHT_MARKER, {"skipped": reason}, overwrite=overwrite) as tmp:
      shutil.copytree(scene.root, tmp, dirs_exist_ok=True)
    return {"skipped": True, "reason": reason, "groups": []}

  model = load_model(checkpoint)
  default_steps, default_guidance = inference_defaults(model)
  steps = default_steps if steps is None else int(steps)
  guidance = default_guidance if guidance is None else float(guidance)
  change_blur_px = change_blur_default(model) if change_blur_px is None else float(change_blur_px)
  group_size = model.frames if group_size is None else int(group_size)
  groups = relight_groups(len(train_frames), ref, group_size)  # validates group_size
  size = model.image_size
  if split.width % size or split.height != split.width:
    raise InputError(scene.root, f"images of {split.width}x{split.height} cannot be box-downsampled to "
                                 f"the model's {size}x{size}")
  srgb = load_split(scene, "train", color_space="srgb")
  inputs = np.clip(data_lib.box_downsample(srgb.images, size), 0, 1) * 2 - 1
  intrinsics = data_lib.scale_intrinsics(srgb.intrinsics, size / srgb.width)
  masks = None if srgb.masks is None else data_lib.box_downsample(srgb.masks[..., None], size)[..., 0]
  guide_images = None
  if prior is not None:
    if not model.record.get("reference_lookup_inputs"):
      raise InputError(checkpoint, "--prior guides the reference lookup; this model does not read one")
    guide_images = data_lib.box_downsample(prior_images, size)  # means of [0, 1] pixels
  lookup = None
  if model.record.get("reference_lookup_inputs"):
    from relight import lookup as lookup_lib
    lookup = lookup_lib.scene_lookup(scene.root, inputs, np.ones(inputs.shape[:3], np.float32) if masks is None
                                     else masks, ref, context=bool(model.record.get("lookup_context_inputs")),
                                     guide_images=guide_images)
  relit = relight_views(model, inputs, srgb.camera_to_world, intrinsics, ref, group_size, steps=steps,
                        guidance=guidance, sampler=sampler, seed=seed, progress=progress, masks=masks,
                        change_blur_px=change_blur_px, lookup=lookup)
  ref_id = train_frames[ref].illumination
  with atomic_dir(out_dir, RELIGHT_MARKER, {"reference": ref, "groups": groups}, overwrite=overwrite) as tmp:
    shutil.copytree(scene.root, tmp, dirs_exist_ok=True)
    out_scene = load_scene(tmp, check_files=False)
    out_scene.root = tmp
    for v, frame in enumerate(out_scene.frames_in("train")):
      frame.is_reference = v == ref
      frame.illumination = ref_id
      if v == ref:
        continue  # the reference already is lit like itself: keep its exact pixels
      up = jax.image.resize(jnp.asarray((relit[v] + 1) / 2), (split.height, split.width, 3), "linear")
      rel = f"relit/{frame.name}.png"
      imageio.write_image(tmp / rel, np.clip(np.asarray(up), 0, 1), color_space="srgb")
      frame.image, frame.color_space = rel, "srgb"
    out_scene.provenance = dict(out_scene.provenance, relight={
        "checkpoint": str(checkpoint), "reference": ref, "groups": groups, "steps": steps,
        "guidance": guidance, "change_blur_px": change_blur_px, "sampler": sampler,
        "model_image_size": size, "prior": None if prior is None else str(prior)})
    save_scene(out_scene, tmp)
  log(f"relight: relit {len(train_frames) - 1} views in {len(groups)} groups of <= {group_size} "
      f"(reference {ref}) -> {out_dir}")
  return {"skipped": False, "groups": groups, "reference": ref}


# ----------------------------------------------------------------------------- main


def _json_object(text: str) -> dict:
  """argparse type: a JSON object (argparse puts the flag's name before our message)."""
  try:
    value = json.loads(text)
  except ValueError as err:
    raise argparse.ArgumentTypeError(f"not JSON ({err}): {text!r}") from None
  if not isinstance(value, dict):
    raise argparse.ArgumentTypeError(f"not a JSON object: {text!r}")
  return value


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m relight.cli", description=__doc__.split("\n\n")[0])
  sub = parser.add_subparsers(dest="command", required=True)
  p = sub.add_parser("relight", help="relight a scene folder into a new scene folder")
  p.add_argument("--checkpoint", required=True, help="training run folder or export folder")
  p.add_argument("--scene", required=True, help="input scene folder")
  p.add_argument("--out", required=True, help="output scene folder")
  p.add_argument("--overwrite", action="store_true",
                 help="replace an existing --out that is not a finished relight output (it is deleted)")
  p.add_argument("--reference", type=int_at_least(0), default=None,
                 help="training-frame index of the reference (default: the scene's)")
  p.add_argument("--group-size", type=int_at_least(2), default=None,
                 help="views per group incl. the reference (default: the model's N)")
  p.add_argument("--steps", type=int_at_least(1), default=None,
                 help="sampler steps (default: the checkpoint's validated setting)")
  p.add_argument("--guidance", type=float, default=None,
                 help="classifier-free guidance scale (default: the checkpoint's validated setting)")
  p.add_argument("--sampler", default="ddim", choices=("ddim", "dpmpp2m"))
  p.add_argument("--change-blur-px", type=float_at_least(0), default=None,
                 help="sigma (pixels at the model's size) of the low-pass of each relit view's change "
                      "inside its mask; 0: none (default: the checkpoint's)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--prior", default=None,
                 help="folder of the training views rendered under the reference's light by a quick "
                      "reconstruction (<frame name>.png): the lookup's albedo guide")
  p.add_argument("--no-progress", action="store_true")
  e = sub.add_parser("export", help="inference checkpoint from a training run")
  e.add_argument("--run", required=True)
  e.add_argument("--out", required=True)
  e.add_argument("--overwrite", action="store_true",
                 help="replace an existing --out that is not a finished export (it is deleted)")
  e.add_argument("--steps", type=int_at_least(1), default=None,
                 help="validated sampler steps (recorded as the default)")
  e.add_argument("--guidance", type=float, default=None, help="validated guidance scale (recorded as the default)")
  e.add_argument("--change-blur-px", type=float_at_least(0), default=None,
                 help="validated low-pass sigma of the relit views' change (recorded as the default)")
  s = sub.add_parser("size", help="paper-size sizing report (eval_shape + compile for a TPU slice or a CPU mesh)")
  from relight.sizing import CONFIG_NAMES  # noqa: PLC0415  (the size command's presets)
  s.add_argument("--config", default="paper", choices=CONFIG_NAMES)
  s.add_argument("--target", default=None,
                 help="TPU topology (v5p:4x4x4, v5e:8x8) or accelerator type (v5p-128): compile with "
                      "the TPU compiler for that slice (needs libtpu: requirements/tpu.txt)")
  s.add_argument("--devices", type=int_at_least(1), default=8, help="simulated CPU devices (without --target)")
  s.add_argument("--unet-fields", type=_json_object, default=None,
                 help='UNetConfig fields replacing the preset\'s, as JSON (a run record\'s "unet_config" or a '
                      'few fields: \'{"channels": [64, 128]}\')')
  s.add_argument("--fsdp", type=int_at_least(1), default=1)
  s.add_argument("--frames", type=int_at_least(2), default=None)
  s.add_argument("--image-size", type=int_at_least(8), default=None)
  s.add_argument("--per-device-batch", type=int_at_least(1), default=1,
                 help="scenes per device (per group of --views devices)")
  s.add_argument("--views", type=int_at_least(1), default=1,
                 help="split each scene's frames over this many devices (a 'views' mesh axis)")
  s.add_argument("--remat", action="store_true", help="recompute UNet block activations in the backward pass")
  s.add_argument("--out", required=True, help="JSON report path (an earlier report there is replaced)")
  s.add_argument("--overwrite", action="store_true", help="replace an existing --out that is not a sizing report")
  args = parser.parse_args(argv)
  return run_cli(lambda: _run(args))


def _run(args) -> None:
  if args.command == "relight":
    check_output_dir(args.out, RELIGHT_MARKER, args.overwrite)  # before the model loads
    relight_scene(args.checkpoint, args.scene, args.out, reference=args.reference,
                  group_size=args.group_size, steps=args.steps, guidance=args.guidance,
                  sampler=args.sampler, seed=args.seed, progress=not args.no_progress,
                  overwrite=args.overwrite, change_blur_px=args.change_blur_px, prior=args.prior)
  elif args.command == "export":
    print(f"exported {export(args.run, args.out, steps=args.steps, guidance=args.guidance, change_blur_px=args.change_blur_px, overwrite=args.overwrite)}")
  else:
    from relight import sizing
    check_output_file(args.out)  # before minutes of compiling
    if Path(args.out).exists() and not (args.overwrite or sizing.is_report(args.out)):
      raise InputError(args.out, "exists and is not a sizing report; choose another --out, "
                                 "or pass --overwrite to replace it")
    # Bad fields, a bad slice name or a missing compiler are said before the subprocess starts.
    try:
      if args.unet_fields:
        sizing.unet_config(args.config, fields=args.unet_fields)
    except InputError:  # the config's own gin file
      raise
    except (TypeError, ValueError) as err:  # gin appends "In call to configurable ..." lines
      raise InputError("--unet-fields", str(err).splitlines()[0]) from None
    if args.target:
      try:
        sizing.parse_target(args.target)
        sizing.require_libtpu()
      except (ValueError, RuntimeError) as err:
        raise InputError("--target", str(err)) from None
    chips = sizing.parse_target(args.target).chips if args.target else args.devices
    if chips % (args.fsdp * args.views):
      raise InputError("--fsdp/--views", f"fsdp {args.fsdp} x views {args.views} must divide the "
                                          f"{chips} devices of {args.target or '--devices'}")
    frames = args.frames or sizing.preset_frames(args.config)
    if frames % args.views:
      raise InputError("--views", f"{args.views} must divide the frames ({frames})")
    common = dict(config=args.config, fsdp=args.fsdp, frames=args.frames, image_size=args.image_size,
                  per_device_batch=args.per_device_batch, remat=args.remat, unet_fields=args.unet_fields,
                  views=args.views)
    if args.target:  # abstract TPU devices: this process can compile for them as it is
      report = sizing.size_step(target=args.target, **common)
    else:  # a CPU mesh of --devices devices needs a fresh jax
      report = sizing.size_in_subprocess(devices=args.devices, **common)
    atomic_write_text(args.out, json.dumps(report, indent=1, allow_nan=False))
    print(sizing.summary(report))


if __name__ == "__main__":
  sys.exit(main())
