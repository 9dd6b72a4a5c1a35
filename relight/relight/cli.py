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
    unchanged, and the CLI says so.
  python -m relight.cli export --run RUN --out CKPT
    Writes an inference checkpoint (EMA weights of both models + record) from a
    training run: what the README demo ships (a few MB).
  python -m relight.cli size [--config paper|tiny] [--target v5p:4x4x4 | --devices 8] [--fsdp 1]
      [--frames N] [--remat] --out REPORT.json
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
from eval.atomic import atomic_dir, atomic_write_text
from eval.errors import InputError
from eval.scene import load_scene, load_split, save_scene
from relight import data as data_lib
from relight import train as train_lib

EXPORT_FILE = "relight_export.json"
PARAMS_FILE = "params.npz"


# ----------------------------------------------------------------------------- checkpoints


def _config(cls, d: dict):
  fields = {f.name for f in dataclasses.fields(cls)}
  return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields})


def _path_key(path) -> str:
  """'/'-joined path; list indices and their string form (after orbax) read alike."""
  return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def _flat(tree) -> dict:
  return {"/" + _path_key(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _unflat(template, flat: dict, where):
  leaves = []
  for p, x in jax.tree_util.tree_flatten_with_path(template)[0]:
    key = "/" + _path_key(p)
    if key not in flat or flat[key].shape != x.shape:
      raise InputError(where, f"checkpoint lacks or mis-shapes parameter {key}")
    leaves.append(jnp.asarray(flat[key], x.dtype))
  return jax.tree.unflatten(jax.tree.structure(template), leaves)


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
  ckpt = Checkpointer(run / "checkpoints", save_every=1, use_async=False)
  step = ckpt.latest_step()
  if step is None:
    raise InputError(run, "training run has no checkpoint")
  import orbax.checkpoint as ocp
  out = ckpt.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                           record=ocp.args.JsonRestore()))
  ckpt.close()
  state = jax.tree.map(np.asarray, out["state"])
  return {"unet": state["unet"]["ema"], "vae": state["vae"]["ema"]}, out["record"]


def export(run, out) -> Path:
  """Inference checkpoint (EMA weights + record) of a training run's latest step."""
  params, record = _read_run(Path(run))
  if record.get("latent_scale") is None:
    raise InputError(run, "run has not reached a denoiser stage (no latent scale yet)")
  with atomic_dir(out) as tmp:
    np.savez(tmp / PARAMS_FILE, **{f"unet{k}": v for k, v in _flat(params["unet"]).items()},
             **{f"vae{k}": v for k, v in _flat(params["vae"]).items()})
    (tmp / EXPORT_FILE).write_text(json.dumps(record, indent=1))
  return Path(out)


def load_model(checkpoint) -> LoadedModel:
  checkpoint = Path(checkpoint)
  lib = train_lib.model_lib()
  if (checkpoint / EXPORT_FILE).exists():
    record = json.loads((checkpoint / EXPORT_FILE).read_text())
    flat = dict(np.load(checkpoint / PARAMS_FILE))
    params = {"unet": {k[4:]: v for k, v in flat.items() if k.startswith("unet")},
              "vae": {k[3:]: v for k, v in flat.items() if k.startswith("vae")}}
  elif (checkpoint / "checkpoints").is_dir():
    raw, record = _read_run(checkpoint)
    params = {"unet": _flat(raw["unet"]), "vae": _flat(raw["vae"])}
  else:
    raise InputError(checkpoint, f"neither an export ({EXPORT_FILE}) nor a training run (checkpoints/)")
  if record.get("latent_scale") is None:
    raise InputError(checkpoint, "checkpoint has no latent scale (VAE stage only)")
  unet_cfg = _config(lib.UNetConfig, record["unet_config"])
  vae_cfg = _config(lib.VAEConfig, record["vae_config"])
  models = []
  for name, make in (("unet", lambda: lib.MultiviewUNet(unet_cfg, rngs=nnx.Rngs(0))),
                     ("vae", lambda: lib.KLAutoencoder(vae_cfg, rngs=nnx.Rngs(0)))):
    graph, template, rest = nnx.split(nnx.eval_shape(make), nnx.Param, ...)
    models.append(nnx.merge(graph, _unflat(nnx.to_pure_dict(template), params[name], checkpoint), rest))
  return LoadedModel(models[0], models[1], float(record["latent_scale"]), int(record["image_size"]),
                     int(record.get("frames", 8)), record)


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


def _relight_group(model: LoadedModel, inputs, c2w, intrinsics, *, steps, guidance, sampler, rng):
  """inputs [N, S, S, 3] in [-1, 1] (view 0 the reference) -> relit [N, S, S, 3] in [-1, 1]."""
  lib = train_lib.model_lib()
  mean, _ = model.vae.encode(jnp.asarray(inputs))
  cond = (mean * model.latent_scale)[None]
  latent_hw, image_hw = cond.shape[2:4], inputs.shape[1:3]
  rays = lib.raymaps(jnp.asarray(c2w), jnp.asarray(intrinsics), latent_hw, image_hw, 0)[None]
  ref = jnp.zeros(cond.shape[:4] + (1,)).at[:, 0].set(1.0)
  z = lib.sample(model.unet, cond, rays.astype(cond.dtype), ref, sampler=sampler, steps=steps,
                 guidance_scale=guidance, rng=rng, schedule=lib.NoiseSchedule())
  return np.asarray(jnp.clip(model.vae.decode(z[0] / model.latent_scale), -1.0, 1.0))


def relight_scene(checkpoint, scene_dir, out_dir, *, reference=None, group_size=None, steps=20,
                  guidance=3.0, sampler="ddim", seed=0, progress=True, log=print) -> dict:
  """Relights scene_dir into out_dir (see module doc). Returns a summary dict."""
  scene = load_scene(scene_dir)
  train_frames = scene.frames_in("train")
  ref = scene.reference_index if reference is None else int(reference)
  if not 0 <= ref < len(train_frames):
    raise InputError(scene.root, f"--reference {ref} out of range (scene has {len(train_frames)} training frames)")
  split = load_split(scene, "train", color_space="linear")
  ids = split.illumination_ids
  if scene.lit_alike():
    reason = f"all {len(ids)} training frames carry illumination id {ids[0]!r}"
  else:
    alike, stats = (measured_lit_alike(split.images, split.masks) if None in ids else (False, {}))
    reason = f"measured consistency test passed ({stats})" if alike else None
  if reason:
    log(f"relight: skipped: inputs already lit alike: {reason}; copying {scene.root} to {out_dir}")
    with atomic_dir(out_dir) as tmp:
      shutil.copytree(scene.root, tmp, dirs_exist_ok=True)
    return {"skipped": True, "reason": reason, "groups": []}

  model = load_model(checkpoint)
  group_size = model.frames if group_size is None else int(group_size)
  groups = relight_groups(len(train_frames), ref, group_size)
  size = model.image_size
  if split.width % size or split.height != split.width:
    raise InputError(scene.root, f"images of {split.width}x{split.height} cannot be box-downsampled to "
                                 f"the model's {size}x{size}")
  srgb = load_split(scene, "train", color_space="srgb")
  inputs = np.clip(data_lib.box_downsample(srgb.images, size), 0, 1) * 2 - 1
  intrinsics = data_lib.scale_intrinsics(srgb.intrinsics, size / srgb.width)
  relit = {}
  from tqdm import tqdm
  bar = tqdm(groups, desc="relight groups", disable=not progress)
  rng = jax.random.key(seed)
  for g, group in enumerate(bar):
    padded = group + [group[1 + k % (len(group) - 1)] for k in range(group_size - len(group))] \
        if len(group) > 1 else group
    out = _relight_group(model, inputs[padded], srgb.camera_to_world[padded], intrinsics[padded],
                         steps=steps, guidance=guidance, sampler=sampler, rng=jax.random.fold_in(rng, g))
    for k, v in enumerate(group[1:], start=1):
      relit[v] = out[k]
  ref_id = train_frames[ref].illumination
  with atomic_dir(out_dir) as tmp:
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
        "guidance": guidance, "sampler": sampler, "model_image_size": size})
    save_scene(out_scene, tmp)
  log(f"relight: relit {len(train_frames) - 1} views in {len(groups)} groups of <= {group_size} "
      f"(reference {ref}) -> {out_dir}")
  return {"skipped": False, "groups": groups, "reference": ref}


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m relight.cli", description=__doc__.split("\n\n")[0])
  sub = parser.add_subparsers(dest="command", required=True)
  p = sub.add_parser("relight", help="relight a scene folder into a new scene folder")
  p.add_argument("--checkpoint", required=True, help="training run folder or export folder")
  p.add_argument("--scene", required=True, help="input scene folder")
  p.add_argument("--out", required=True, help="output scene folder")
  p.add_argument("--reference", type=int, default=None, help="training-frame index of the reference (default: the scene's)")
  p.add_argument("--group-size", type=int, default=None, help="views per group incl. the reference (default: the model's N)")
  p.add_argument("--steps", type=int, default=20, help="sampler steps")
  p.add_argument("--guidance", type=float, default=3.0, help="classifier-free guidance scale")
  p.add_argument("--sampler", default="ddim", choices=("ddim", "dpmpp2m"))
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--no-progress", action="store_true")
  e = sub.add_parser("export", help="inference checkpoint from a training run")
  e.add_argument("--run", required=True)
  e.add_argument("--out", required=True)
  s = sub.add_parser("size", help="paper-size sizing report (eval_shape + compile for a TPU slice or a CPU mesh)")
  s.add_argument("--config", default="paper", choices=("paper", "tiny"))
  s.add_argument("--target", default=None,
                 help="TPU topology (v5p:4x4x4, v5e:8x8) or accelerator type (v5p-128): compile with "
                      "the TPU compiler for that slice (needs libtpu: requirements/tpu.txt)")
  s.add_argument("--devices", type=int, default=8, help="simulated CPU devices (without --target)")
  s.add_argument("--fsdp", type=int, default=1)
  s.add_argument("--frames", type=int, default=None)
  s.add_argument("--image-size", type=int, default=None)
  s.add_argument("--per-device-batch", type=int, default=1)
  s.add_argument("--remat", action="store_true", help="recompute UNet block activations in the backward pass")
  s.add_argument("--out", required=True, help="JSON report path")
  args = parser.parse_args(argv)
  try:
    if args.command == "relight":
      relight_scene(args.checkpoint, args.scene, args.out, reference=args.reference,
                    group_size=args.group_size, steps=args.steps, guidance=args.guidance,
                    sampler=args.sampler, seed=args.seed, progress=not args.no_progress)
    elif args.command == "export":
      print(f"exported {export(args.run, args.out)}")
    else:
      from relight import sizing
      if args.target:  # a bad name or a missing compiler is said before the subprocess starts
        try:
          sizing.parse_target(args.target)
          sizing.require_libtpu()
        except (ValueError, RuntimeError) as err:
          print(f"error: --target: {err}", file=sys.stderr)
          return 2
      report = sizing.size_in_subprocess(config=args.config, devices=args.devices, fsdp=args.fsdp,
                                         target=args.target,
                                         frames=args.frames, image_size=args.image_size,
                                         per_device_batch=args.per_device_batch, remat=args.remat)
      atomic_write_text(args.out, json.dumps(report, indent=1))
      print(sizing.summary(report))
  except InputError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
