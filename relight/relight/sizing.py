"""Paper-size sizing without the hardware.

Builds the denoiser's train state abstractly (nnx.eval_shape: no parameter is
allocated), then lowers and compiles the sharded denoiser train step (the
trainer's own `StepFns.unet_update`: loss, grads, clipped Adam, EMA) for a
simulated mesh of CPU devices, and reads XLA's analyses of the compiled
program:
  cost_analysis()   -> FLOPs of one step (per device; x devices for the step)
  memory_analysis() -> per-device bytes: arguments (params, optimizer state,
                       EMA, batch), outputs, temporaries (activations), aliasing
                       (donated state)
The simulated mesh lives in a subprocess started with JAX_NUM_CPU_DEVICES
(`size_in_subprocess`), because a process's device count is fixed when jax
starts. CPU compilation picks CPU kernels (blockwise attention), so memory and
FLOPs are those of the same math on a TPU/GPU, not of its fused kernels.

  python -m relight.cli size --config paper --devices 8 --out sizing.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx

from relight import mesh as mesh_lib
from relight import schedule as schedule_lib
from relight import train as train_lib
from relight import unet as unet_lib
from relight import vae as vae_lib

PAPER_GIN = train_lib.GIN_DIR / "paper.gin"  # the paper's settings: the one place they are written
TINY = {"image_size": 32, "frames": 4, "compute_dtype": "float32"}  # UNetConfig / VAEConfig defaults


def _configs(config: str) -> dict:
  """{"unet", "vae", "image_size", "frames", "compute_dtype"} of the named config:
  "paper" is gin_configs/relight/paper.gin as the trainer reads it, "tiny" the code defaults."""
  if config == "paper":
    return train_lib.configs_from_gin(PAPER_GIN)
  return dict(TINY, unet=unet_lib.UNetConfig(), vae=vae_lib.VAEConfig())


def _bytes(mem, name):
  return int(getattr(mem, name, 0) or 0)


def unet_train_step(*, config: str = "paper", fsdp: int = 1, frames: int | None = None,
                    image_size: int | None = None, per_device_batch: int = 1, remat: bool = False):
  """(jitted sharded denoiser step, abstract args, facts) on all of this process's devices.

  config: "paper" (gin_configs/relight/paper.gin) or "tiny" (the code's defaults).
  remat: recompute each UNet block's activations in the backward pass (UNetConfig.remat).
  """
  preset = _configs(config)
  frames = frames or preset["frames"]
  image_size = image_size or preset["image_size"]
  # The flag, not the gin file, decides remat: the report shows what it saves.
  unet_cfg = dataclasses.replace(preset["unet"], remat=remat)
  vae_cfg = preset["vae"]
  latent = image_size // vae_cfg.downsampling
  mesh = mesh_lib.make_mesh(None, fsdp)
  batch = per_device_batch * mesh_lib.batch_parallelism(mesh)
  dtype = jnp.dtype(preset["compute_dtype"])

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
  fns = train_lib.StepFns(graph, rest, None, None, None, tx, schedule_lib.NoiseSchedule(), 0.9999, 0.0, 0.1, dtype)
  state_sh = mesh_lib.state_shardings(mesh, part)
  rep = mesh_lib.replicated(mesh)
  step = jax.jit(lambda p, b, r, lr, s: fns.unet_update(p, b, r, lr, s),
                 in_shardings=(state_sh, mesh_lib.batch_shardings(mesh, latent_batch), rep, rep, rep),
                 out_shardings=(state_sh, rep), donate_argnums=(0,))
  args = (part, latent_batch, jax.eval_shape(lambda: jax.random.key(0)),
          jax.ShapeDtypeStruct((), jnp.float32), jax.ShapeDtypeStruct((), jnp.int32))
  num_params = sum(math.prod(p.shape) for p in jax.tree.leaves(params))
  facts = {
      "config": config, "image_size": image_size, "latent_hw": [latent, latent], "frames": frames,
      "tokens_per_scene_top_level": frames * latent * latent, "global_batch_scenes": batch,
      "per_device_batch": per_device_batch, "mesh": dict(mesh.shape), "devices": mesh.devices.size,
      "compute_dtype": str(dtype), "unet_params": num_params, "unet_config": train_lib._config_dict(unet_cfg),
      "state_bytes_total": 4 * 4 * num_params,  # params + EMA + Adam mu, nu (f32)
  }
  return step, args, facts, (mesh, state_sh)


def size_step(*, config: str = "paper", fsdp: int = 1, frames: int | None = None,
              image_size: int | None = None, per_device_batch: int = 1, remat: bool = False,
              compile: bool = True) -> dict:
  """Sizing report of the denoiser train step on all of this process's devices."""
  step, args, report, _ = unet_train_step(config=config, fsdp=fsdp, frames=frames,
                                          image_size=image_size, per_device_batch=per_device_batch,
                                          remat=remat)
  devices = report["devices"]
  t0 = time.perf_counter()
  lowered = step.lower(*args)
  report["lower_seconds"] = round(time.perf_counter() - t0, 2)
  pre = lowered.cost_analysis() or {}
  if isinstance(pre, (list, tuple)):
    pre = pre[0] if pre else {}
  report["flops_per_step_unpartitioned"] = float(pre.get("flops", float("nan")))
  if compile:
    t0 = time.perf_counter()
    compiled = lowered.compile()
    report["compile_seconds"] = round(time.perf_counter() - t0, 2)
    cost = compiled.cost_analysis() or {}
    if isinstance(cost, (list, tuple)):
      cost = cost[0] if cost else {}
    flops = float(cost.get("flops", float("nan")))
    report["flops_per_device"] = flops
    report["flops_per_step"] = flops * devices
    report["bytes_accessed_per_device"] = float(cost.get("bytes accessed", float("nan")))
    mem = compiled.memory_analysis()
    names = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
             "temp_size_in_bytes", "generated_code_size_in_bytes")
    m = {n: _bytes(mem, n) for n in names}
    m["peak_estimate_bytes"] = (m["argument_size_in_bytes"] + m["output_size_in_bytes"]
                                - m["alias_size_in_bytes"] + m["temp_size_in_bytes"])
    report["per_device_memory"] = m
  return report


def is_report(path) -> bool:
  """Whether `path` holds a sizing report (size_step's JSON): one the size CLI may replace."""
  try:
    report = json.loads(Path(path).read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError):
    return False
  return isinstance(report, dict) and {"config", "unet_params", "unet_config", "mesh"} <= set(report)


def summary(report: dict) -> str:
  gib = lambda b: f"{b / 2 ** 30:.2f} GiB"
  lines = [f"{report['config']} config: {report['unet_params'] / 1e6:.1f} M UNet params, "
           f"{report['frames']} frames at {report['image_size']} px (latents {report['latent_hw']}), "
           f"batch {report['global_batch_scenes']} scenes on mesh {report['mesh']}, {report['compute_dtype']}"
           f"{', remat' if report['unet_config'].get('remat') else ''}"]
  if "flops_per_step" in report:
    m = report["per_device_memory"]
    lines.append(f"FLOPs/step {report['flops_per_step']:.3e} ({report['flops_per_device']:.3e} per device); "
                 f"per-device memory: args {gib(m['argument_size_in_bytes'])}, temps {gib(m['temp_size_in_bytes'])}, "
                 f"peak ~{gib(m['peak_estimate_bytes'])}; compile {report['compile_seconds']} s")
  return "\n".join(lines)


def size_in_subprocess(*, devices: int, timeout: float = 3600, **kwargs) -> dict:
  """size_step in a fresh process with `devices` simulated CPU devices."""
  env = dict(os.environ, JAX_NUM_CPU_DEVICES=str(devices), JAX_PLATFORMS="cpu")
  argv = [sys.executable, "-m", "relight.sizing", "--json"]
  for k, v in kwargs.items():
    if isinstance(v, bool):  # store_true flags
      argv += [f"--{k.replace('_', '-')}"] if v else []
    elif v is not None:
      argv += [f"--{k.replace('_', '-')}", str(v)]
  proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
  if proc.returncode:
    raise RuntimeError(f"sizing subprocess failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}")
  return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
  p = argparse.ArgumentParser(description="Sizing report on this process's devices (see module doc).")
  p.add_argument("--config", default="paper", choices=("paper", "tiny"))
  p.add_argument("--fsdp", type=int, default=1)
  p.add_argument("--frames", type=int, default=None)
  p.add_argument("--image-size", type=int, default=None)
  p.add_argument("--per-device-batch", type=int, default=1)
  p.add_argument("--remat", action="store_true", help="recompute block activations in the backward pass")
  p.add_argument("--json", action="store_true", help="print the report as one JSON line")
  a = p.parse_args(argv)
  report = size_step(config=a.config, fsdp=a.fsdp, frames=a.frames, image_size=a.image_size,
                     per_device_batch=a.per_device_batch, remat=a.remat)
  print(json.dumps(report) if a.json else summary(report))


if __name__ == "__main__":
  main()
