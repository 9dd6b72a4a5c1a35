"""Paper-size sizing without the hardware, by the compiler of the target.

Builds the denoiser's train state abstractly (nnx.eval_shape: no parameter is
allocated), then lowers and compiles the sharded denoiser train step (the
trainer's own `StepFns.unet_update`: loss, grads, clipped Adam, EMA) for a mesh
of the target's devices, and reads XLA's analyses of the compiled program:
  cost_analysis()   -> FLOPs of one step (per device; x devices for the step),
                       and on TPU `optimal_seconds`, the compiler's estimate of
                       the step time
  memory_analysis() -> per-device bytes: arguments (params, optimizer state,
                       EMA, batch), outputs, temporaries (activations), aliasing
                       (donated state)
Configs: "paper" is gin_configs/relight/paper.gin as the trainer reads it
(train.configs_from_gin), "cpu64" gin_configs/relight/cpu64.gin (the shipped CPU-scale
model), "tiny" the code's defaults; --remat is the flag's, and
--unet-fields replaces UNetConfig fields.
Targets:
  --target v5p:4x4x4 (any TPU topology name, or an accelerator type such as
    v5p-128 / v5litepod-64 / v6e-64): the abstract devices of
    `jax.experimental.topologies.get_topology_desc` (needs libtpu: the `tpu`
    extra, requirements/tpu.txt), compiled by the TPU compiler, with the kernels
    a TPU run executes (splash attention). A step that does not fit the chip's
    HBM fails to compile; the report then says `fits: false` and what was used.
  no target: a simulated mesh of `--devices` CPU devices in a subprocess
    (`size_in_subprocess`; a process's CPU device count is fixed when jax
    starts); CPU kernels and CPU scheduling, so memory is an upper bound only.

  python -m relight.cli size --config paper --target v5p:4x4x4 --frames 64 --remat --out sizing.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

from eval import compile_level
from relight import attention as attn_lib
from relight import mesh as mesh_lib
from relight import schedule as schedule_lib
from relight import train as train_lib
from relight import unet as unet_lib
from relight import vae as vae_lib
from relight.topology import PEAK_BF16_FLOPS, Target, parse_target, roofline_seconds  # noqa: F401  (sizing's names for them)

PAPER_GIN = train_lib.GIN_DIR / "paper.gin"  # the paper's settings: the one place they are written
# Named configs read from gin files (the shipped CPU-scale model: cpu64.gin); "tiny" is the code's defaults.
GIN_CONFIGS = {"paper": PAPER_GIN, "cpu64": train_lib.GIN_DIR / "cpu64.gin"}
CONFIG_NAMES = (*GIN_CONFIGS, "tiny")
TINY = {"image_size": 32, "frames": 4, "compute_dtype": "float32"}  # UNetConfig / VAEConfig defaults


def _configs(config: str) -> dict:
  """{"unet", "vae", "image_size", "frames", "compute_dtype"} of the named config:
  "paper" is gin_configs/relight/paper.gin as the trainer reads it, "cpu64" cpu64.gin (the
  shipped CPU-scale model), "tiny" the code defaults."""
  if config in GIN_CONFIGS:
    return train_lib.configs_from_gin(GIN_CONFIGS[config])
  return dict(TINY, unet=unet_lib.UNetConfig(), vae=vae_lib.VAEConfig())


def preset_frames(config: str) -> int:
  """The frames per scene of the named config (what --frames defaults to)."""
  return _configs(config)["frames"]


def require_libtpu() -> None:
  """Raises RuntimeError naming the fix when the TPU compiler (libtpu) is not installed."""
  try:
    import libtpu  # noqa: F401  (optional: the `tpu` extra)
  except ImportError as err:
    raise RuntimeError("compiling for a TPU target needs libtpu: pip install -r requirements/tpu.txt "
                       "(or the `tpu` extra of mvrelight-relight)") from err


def target_devices(target: Target) -> list:
  """The abstract devices of a TPU slice (no TPU needed; libtpu compiles for them)."""
  require_libtpu()
  # Without a TPU VM's metadata libtpu warns at start-up; these name the slice instead.
  os.environ.setdefault("TPU_ACCELERATOR_TYPE", target.accelerator_type)
  os.environ.setdefault("TPU_WORKER_HOSTNAMES", ",".join(["localhost"] * target.hosts))
  # No chip is opened, so several compiling processes (test workers, a background paper
  # compile) may share libtpu; its lockfile is for owning real TPUs.
  os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")
  from jax.experimental import topologies
  return list(topologies.get_topology_desc(topology_name=target.topology, platform="tpu").devices)


def _bytes(mem, name):
  return int(getattr(mem, name, 0) or 0)


def unet_config(config: str = "paper", *, remat: bool = False, platform: str | None = None,
                fields: dict | None = None, preset: dict | None = None):
  """The UNet config sized, with the attention kernel a run on `platform` executes.

  preset: `_configs(config)` when the caller has read it already.
  fields: UNetConfig fields replacing the preset's (a run record's "unet_config", or a
  few of them): sizes another model at the preset's image size and frames.
  """
  preset = preset or _configs(config)
  cfg = preset["unet"]
  if fields:
    known = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(fields) - known)
    if unknown:
      raise ValueError(f"unknown UNetConfig fields {unknown} (fields: {', '.join(sorted(known))})")
    cfg = dataclasses.replace(cfg, **{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
  # The flag, not the gin file, decides remat: the report shows what it saves.
  cfg = dataclasses.replace(cfg, remat=remat)
  if cfg.attention_impl is None:  # the model would pick by the host's backend, not the target's
    dtype = preset["compute_dtype"]
    impl = attn_lib.select_implementation(jnp.dtype(dtype), cfg.head_dim, backend=platform)
    cfg = dataclasses.replace(cfg, attention_impl=impl)
  return cfg


def unet_train_step(*, config: str = "paper", fsdp: int = 1, frames: int | None = None,
                    image_size: int | None = None, per_device_batch: int = 1, remat: bool = False,
                    devices=None, compute_dtype: str | None = None, unet_fields: dict | None = None,
                    views: int = 1):
  """(jitted sharded denoiser step, abstract args, facts, (mesh, state shardings)).

  config: "paper" (gin_configs/relight/paper.gin), "cpu64" (cpu64.gin) or "tiny" (the code's defaults).
  devices: the mesh's devices (default: all of this process's); abstract TPU
    devices (`target_devices`) compile for that slice.
  remat: recompute each UNet block's activations in the backward pass (UNetConfig.remat).
  unet_fields: UNetConfig fields replacing the preset's (`unet_config`).
  views: split each scene's frames over this many devices (the mesh's 'views' axis;
    `per_device_batch` is then scenes per group of `views` devices).
  """
  preset = _configs(config)
  frames = frames or preset["frames"]
  image_size = image_size or preset["image_size"]
  if frames % views:
    raise ValueError(f"views={views} must divide frames ({frames})")
  mesh = mesh_lib.make_mesh(None, fsdp, devices=devices, views=views)
  platform = mesh.devices.flat[0].platform
  unet_cfg = unet_config(config, remat=remat, platform=platform, fields=unet_fields, preset=preset)
  vae_cfg = preset["vae"]
  latent = image_size // vae_cfg.downsampling
  batch = per_device_batch * mesh_lib.batch_parallelism(mesh)
  dtype = jnp.dtype(compute_dtype or preset["compute_dtype"])

  abstract = nnx.eval_shape(lambda: unet_lib.MultiviewUNet(unet_cfg, rngs=nnx.Rngs(0)))
  graph, params, rest = nnx.split(abstract, nnx.Param, ...)
  params = nnx.to_pure_dict(params)
  tx = train_lib.optimizer(1.0)
  part = {"params": params, "opt": jax.eval_shape(tx.init, params), "ema": params}
  c = unet_cfg.latent_channels
  latents = jax.ShapeDtypeStruct((batch, frames, latent, latent, c), jnp.float32)
  latent_batch = {"target_latents": latents, "cond_latents": latents,
                  "raymaps": jax.ShapeDtypeStruct((batch, frames, latent, latent, 6), jnp.float32),
                  "reference_map": jax.ShapeDtypeStruct((batch, frames, latent, latent, 1), jnp.float32)}
  fns = train_lib.StepFns(graph, rest, None, None, None, tx, schedule_lib.NoiseSchedule(), 0.9999, 0.0,
                          0.1, dtype)
  state_sh = mesh_lib.state_shardings(mesh, part)
  rep = mesh_lib.replicated(mesh)
  step = jax.jit(fns.unet_update,
                 in_shardings=(state_sh, mesh_lib.batch_shardings(mesh, latent_batch), rep, rep, rep),
                 out_shardings=(state_sh, rep), donate_argnums=(0,))
  args = (part, latent_batch, jax.eval_shape(lambda: jax.random.key(0)),
          jax.ShapeDtypeStruct((), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32))
  num_params = sum(math.prod(p.shape) for p in jax.tree.leaves(params))
  facts = {
      "config": config, "image_size": image_size, "latent_hw": [latent, latent], "frames": frames,
      "tokens_per_scene_top_level": frames * latent * latent, "global_batch_scenes": batch,
      "per_device_batch": per_device_batch, "mesh": dict(mesh.shape), "devices": mesh.devices.size,
      "views_split": views, "scenes_per_device": per_device_batch / views,
      "platform": platform, "device_kind": mesh.devices.flat[0].device_kind,
      "attention_impl": unet_cfg.attention_impl,
      "compute_dtype": str(dtype), "unet_params": num_params, "unet_config": train_lib._config_dict(unet_cfg),
      "state_bytes_total": 4 * 4 * num_params,  # params + EMA + Adam mu, nu (f32)
  }
  return step, args, facts, (mesh, state_sh)


def size_step(*, config: str = "paper", fsdp: int = 1, frames: int | None = None,
              image_size: int | None = None, per_device_batch: int = 1, remat: bool = False,
              compile: bool = True, target: str | None = None, unet_fields: dict | None = None,
              views: int = 1) -> dict:
  """Sizing report of the denoiser train step on a TPU `target`, or this process's devices."""
  tpu = parse_target(target) if target else None
  devices = target_devices(tpu) if tpu else None
  step, args, report, (mesh, _) = unet_train_step(config=config, fsdp=fsdp, frames=frames,
                                                  image_size=image_size, per_device_batch=per_device_batch,
                                                  remat=remat, devices=devices, unet_fields=unet_fields,
                                                  views=views)
  if tpu:
    report.update(target=tpu.topology, accelerator_type=tpu.accelerator_type, chips=tpu.chips,
                  hosts=tpu.hosts, peak_bf16_flops_per_chip=PEAK_BF16_FLOPS[tpu.kind])
  t0 = time.perf_counter()
  with jax.set_mesh(mesh):  # the context mesh the per-shard (Mosaic) kernels are mapped over
    lowered = step.trace(*args).lower()
  report["lower_seconds"] = round(time.perf_counter() - t0, 2)
  report["flops_per_step_unpartitioned"] = _figure(_first(lowered.cost_analysis()), "flops")
  if compile:
    report.update(_compiled_analyses(lowered, report["devices"], report["platform"]))
    if tpu and report.get("flops_per_device"):  # the step time's floor on the chip
      report["roofline_step_seconds"] = roofline_seconds(tpu.kind, report["flops_per_device"],
                                                         report["bytes_accessed_per_device"])
  return report


def _figure(cost: dict, key: str) -> float | None:
  """One figure of a cost analysis; None (JSON null) where this backend does not give it.
  (The CPU/TPU cost models leave out some keys; NaN would make the report invalid JSON.)"""
  value = cost.get(key)
  return None if value is None or value != value else float(value)


def _first(cost):
  """cost_analysis() is a dict, or (older jax) a list of one dict per program."""
  if isinstance(cost, (list, tuple)):
    return cost[0] if cost else {}
  return cost or {}


# The step is compiled to be analysed, never run: on CPU at LLVM -O0, whose XLA memory and
# cost analyses are those of the default level (the tests' one-level UNet on 8 CPU devices,
# 2026-12-21: the same temp, argument, output bytes, FLOPs and bytes accessed; compile
# 21.7 s -> 15.2 s). The TPU compiler keeps its defaults.
def _compiled_analyses(lowered, devices: int, platform: str) -> dict:
  """Compile; FLOPs, the compiler's time estimate and per-device memory, or why it does not fit."""
  t0 = time.perf_counter()
  try:
    compiled = lowered.compile(compiler_options=dict(compile_level.O0) if platform == "cpu" else None)
  except Exception as err:  # the TPU compiler refuses a program larger than the chip's HBM
    message = str(err)
    if "RESOURCE_EXHAUSTED" not in message and "Ran out of memory" not in message:
      raise
    return {"compile_seconds": round(time.perf_counter() - t0, 2), "fits": False,
            "compile_error": message[:2000], **_oom_figures(message)}
  out = {"compile_seconds": round(time.perf_counter() - t0, 2), "fits": True}
  cost = _first(compiled.cost_analysis())
  flops = _figure(cost, "flops")
  out["flops_per_device"] = flops
  out["flops_per_step"] = None if flops is None else flops * devices
  out["bytes_accessed_per_device"] = _figure(cost, "bytes accessed")
  if "optimal_seconds" in cost:  # TPU: the compiler's estimate of one step
    # -1 where its cost model does not cover the program (seen with a 'views' axis, and
    # with the paper step split 64 ways over 'fsdp').
    est = float(cost["optimal_seconds"])
    out["est_step_seconds"] = est if est >= 0 else None
  # Pallas/Mosaic kernels (splash attention) in the program: what a TPU run executes.
  out["mosaic_kernels"] = compiled.as_text().count('custom_call_target="tpu_custom_call"')
  mem = compiled.memory_analysis()
  names = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
           "temp_size_in_bytes", "generated_code_size_in_bytes")
  m = {n: _bytes(mem, n) for n in names}
  m["peak_estimate_bytes"] = (m["argument_size_in_bytes"] + m["output_size_in_bytes"]
                              - m["alias_size_in_bytes"] + m["temp_size_in_bytes"])
  out["per_device_memory"] = m
  return out


def _oom_figures(message: str) -> dict:
  """'Used 40.2G of 15.75G hbm.' -> bytes used and the chip's capacity, when the compiler says."""
  units = {"": 1, "k": 2 ** 10, "m": 2 ** 20, "g": 2 ** 30, "t": 2 ** 40}
  m = re.search(r"Used ([\d.]+)([KMGT]?)i?B? of ([\d.]+)([KMGT]?)i?B? hbm", message, re.IGNORECASE)
  if not m:
    return {}
  to_bytes = lambda x, u: int(float(x) * units[u.lower()])
  return {"needed_bytes": to_bytes(m[1], m[2]), "hbm_bytes": to_bytes(m[3], m[4])}


def is_report(path) -> bool:
  """Whether `path` holds a sizing report (size_step's JSON): one the size CLI may replace."""
  try:
    report = json.loads(Path(path).read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError):
    return False
  return isinstance(report, dict) and {"config", "unet_params", "unet_config", "mesh"} <= set(report)


def summary(report: dict) -> str:
  gib = lambda b: f"{b / 2 ** 30:.2f} GiB"
  where = (f"{report['target']} ({report['device_kind']}, {report['accelerator_type']})"
           if "target" in report else f"{report['devices']} {report.get('platform', 'cpu')} devices")
  lines = [f"{report['config']} config: {report['unet_params'] / 1e6:.1f} M UNet params, "
           f"{report['frames']} frames at {report['image_size']} px (latents {report['latent_hw']}), "
           f"batch {report['global_batch_scenes']} scenes on mesh {report['mesh']} of {where}, "
           f"{report['compute_dtype']}, attention {report.get('attention_impl')}"
           f"{', remat' if report['unet_config'].get('remat') else ''}"]
  if report.get("fits") is False:
    used = report.get("needed_bytes")
    lines.append(f"does not fit: the compiler ran out of HBM"
                 + (f" (needs {gib(used)} of {gib(report['hbm_bytes'])})" if used else "")
                 + f"; compile {report['compile_seconds']} s")
  elif "flops_per_step" in report:
    m = report["per_device_memory"]
    est = (f"; est. step {report['est_step_seconds']:.3g} s" if report.get("est_step_seconds") is not None
           else "; est. step n/a (no compiler estimate)" if "est_step_seconds" in report else "")
    if "roofline_step_seconds" in report:
      est += f" (roofline {report['roofline_step_seconds']:.3g} s)"
    sci = lambda x: "n/a" if x is None else f"{x:.3e}"  # noqa: E731  (null: no cost-model figure)
    lines.append(f"FLOPs/step {sci(report['flops_per_step'])} ({sci(report['flops_per_device'])} per device); "
                 f"per-device memory: args {gib(m['argument_size_in_bytes'])}, temps {gib(m['temp_size_in_bytes'])}, "
                 f"peak ~{gib(m['peak_estimate_bytes'])}{est}; compile {report['compile_seconds']} s")
  return "\n".join(lines)


def size_in_subprocess(*, devices: int = 8, timeout: float = 7200, **kwargs) -> dict:
  """size_step in a fresh process: `devices` simulated CPU devices (fixed when jax starts),
  or kwargs' TPU `target` (relight.cli compiles for a target in its own process)."""
  env = dict(os.environ, JAX_NUM_CPU_DEVICES=str(devices), JAX_PLATFORMS="cpu")
  argv = [sys.executable, "-m", "relight.sizing", "--json"]
  for k, v in kwargs.items():
    if isinstance(v, bool):  # store_true flags
      argv += [f"--{k.replace('_', '-')}"] if v else []
    elif isinstance(v, dict):
      argv += [f"--{k.replace('_', '-')}", json.dumps(v)]
    elif v is not None:
      argv += [f"--{k.replace('_', '-')}", str(v)]
  proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
  if proc.returncode:
    raise RuntimeError(f"sizing subprocess failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}")
  return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
  p = argparse.ArgumentParser(description="Sizing report on this process's devices (see module doc).")
  p.add_argument("--config", default="paper", choices=CONFIG_NAMES)
  p.add_argument("--target", default=None, help="TPU topology (v5p:4x4x4) or accelerator type (v5p-128)")
  p.add_argument("--fsdp", type=int, default=1)
  p.add_argument("--frames", type=int, default=None)
  p.add_argument("--image-size", type=int, default=None)
  p.add_argument("--per-device-batch", type=int, default=1)
  p.add_argument("--views", type=int, default=1, help="split each scene's frames over this many devices")
  p.add_argument("--remat", action="store_true", help="recompute block activations in the backward pass")
  p.add_argument("--unet-fields", type=json.loads, default=None,
                 help='UNetConfig fields replacing the preset\'s, as JSON: \'{"channels": [16]}\'')
  p.add_argument("--json", action="store_true", help="print the report as one JSON line")
  a = p.parse_args(argv)
  report = size_step(config=a.config, fsdp=a.fsdp, frames=a.frames, image_size=a.image_size,
                     per_device_batch=a.per_device_batch, remat=a.remat, target=a.target,
                     unet_fields=a.unet_fields, views=a.views)
  print(json.dumps(report, allow_nan=False) if a.json else summary(report))


if __name__ == "__main__":
  main()
