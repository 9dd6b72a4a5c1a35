"""Relight trainer bench: denoiser train-step time and memory against N, MFU, and
scaling over CPU devices, at the tiny config (32 px images, 4x4x8 latents), or
(--config cpu64) the shipped CPU-scale model's step at its training batch.

  flock /tmp/bench.lock python bench/bench_relight_train.py            # real figures
  python bench/bench_relight_train.py --config cpu64 [--dtype bfloat16]  # the shipped CPU model's step
  python bench/bench_relight_train.py --quick                          # seconds-ish check

Per N in {1, 8, 16, 32, 64}: the trainer's sharded denoiser step
(relight.sizing.unet_train_step: loss, grads, clipped Adam, EMA) on 1 device,
batch 1 scene; median step time over a few steps; peak memory from XLA's
memory_analysis of the compiled step (arguments + outputs - aliased + temps)
and the process's peak RSS; FLOPs from cost_analysis; MFU = FLOPs / time /
measured peak, where the peak is the f32 matmul rate of this CPU (a timed
2048^2 jnp.dot). Scaling: the same step at N = 8 with a global batch of 8
scenes on 1, 2, 4, 8 CPU devices, each in a subprocess (JAX_NUM_CPU_DEVICES),
reported as speed-up over 1 device. On a 2-core machine 8 "devices" share 2
cores, so expect ~2x at best: the figure checks sharding overheads, not
hardware scaling.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval import platforms


# Per config: the N measured, scenes per step, whether the device-scaling part runs. cpu64's
# batch and N are its training run's (gin_configs/relight/cpu64.gin: batch 4, stages N = 2, 4, 8).
RUNS = {"tiny": {"frames": [1, 8, 16, 32, 64], "batch": 1, "scaling": True},
        "cpu64": {"frames": [2, 4, 8], "batch": 4, "scaling": False}}


def matmul_peak_flops(n=2048, reps=5):
  a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), jnp.float32)
  f = jax.jit(lambda x, y: x @ y)
  f(a, a).block_until_ready()
  times = []
  for _ in range(reps):
    t = time.perf_counter()
    f(a, a).block_until_ready()
    times.append(time.perf_counter() - t)
  return 2 * n ** 3 / min(times)


def concrete(args, mesh_info):
  """Concrete arrays for the abstract step args (host-drawn params, random latents)."""
  mesh, state_sh = mesh_info
  part, batch, _, _, _ = args
  rng = np.random.default_rng(0)
  draw = lambda s: ((0.02 * rng.standard_normal(s.shape)).astype(s.dtype)
                    if jnp.issubdtype(s.dtype, jnp.floating) else np.zeros(s.shape, s.dtype))
  part = jax.device_put(jax.tree.map(draw, part), state_sh)
  batch = {k: jnp.asarray(rng.standard_normal(v.shape).astype(np.float32)) for k, v in batch.items()}
  batch["reference_map"] = jnp.zeros_like(batch["reference_map"]).at[:, 0].set(1.0)
  return part, batch


def time_step(frames, per_device_batch=1, steps=3, config="tiny", compute_dtype=None):
  from relight import sizing
  step, args, facts, mesh_info = sizing.unet_train_step(config=config, frames=frames,
                                                        image_size=32 if config == "tiny" else None,
                                                        per_device_batch=per_device_batch,
                                                        compute_dtype=compute_dtype)
  t0 = time.perf_counter()
  compiled = step.lower(*args).compile()
  compile_s = time.perf_counter() - t0
  mem = compiled.memory_analysis()
  peak = mem.argument_size_in_bytes + mem.output_size_in_bytes - mem.alias_size_in_bytes + mem.temp_size_in_bytes
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  flops = float(cost.get("flops", float("nan"))) * facts["devices"]
  part, batch = concrete(args, mesh_info)
  times = []
  for i in range(steps + 1):
    t = time.perf_counter()
    part, metrics = compiled(part, batch, jax.random.key(i), jnp.float32(1e-4), jnp.int32(i))
    jax.block_until_ready(metrics["loss"])
    if i:  # the first call pays one-off costs
      times.append(time.perf_counter() - t)
  return {"frames": frames, "step_s": float(np.median(times)), "compile_s": compile_s,
          "xla_peak_bytes": int(peak), "xla_temp_bytes": int(mem.temp_size_in_bytes), "flops": flops,
          "rss_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
          "devices": facts["devices"], "global_batch": facts["global_batch_scenes"]}


def scaling_child(devices, frames, global_batch):
  r = time_step(frames, per_device_batch=global_batch // devices)
  print(json.dumps(r))


def main():
  platforms.skip_absent_tpu()  # eval.platforms: no libtpu start-up errors on a CPU box
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--quick", action="store_true", help="N in {1, 2}, devices {1, 2}: a check, not figures")
  p.add_argument("--config", default="tiny", choices=tuple(RUNS),
                 help="tiny: the code's defaults at 32 px; cpu64: the shipped CPU model (cpu64.gin) at its "
                      "training batch and stages' N, without the scaling part")
  p.add_argument("--dtype", default=None, choices=("float32", "bfloat16"), help="compute dtype (default: the config's)")
  p.add_argument("--child", nargs=3, type=int, help=argparse.SUPPRESS)
  a = p.parse_args()
  if a.child:
    scaling_child(*a.child)
    return
  run = RUNS[a.config]
  frames_list = [1, 2] if a.quick else run["frames"]
  device_list = [1, 2] if a.quick else [1, 2, 4, 8]
  peak = matmul_peak_flops(512 if a.quick else 2048)
  print(f"measured f32 matmul peak of this CPU: {peak / 1e9:.1f} GFLOP/s (shared machine: noisy)")
  print(f"config {a.config}, {run['batch']} scene(s) per step, compute dtype {a.dtype or 'the config default'}")
  print(f"{'N':>4} {'step s':>9} {'XLA peak MB':>12} {'temps MB':>9} {'GFLOP/step':>11} {'MFU':>7} {'compile s':>10}")
  rows = []
  for n in frames_list:
    r = time_step(n, per_device_batch=run["batch"], steps=2 if a.quick else 3, config=a.config,
                  compute_dtype=a.dtype)
    rows.append(r)
    mfu = r["flops"] / r["step_s"] / peak
    print(f"{n:>4} {r['step_s']:>9.4f} {r['xla_peak_bytes'] / 2**20:>12.2f} {r['xla_temp_bytes'] / 2**20:>9.2f} "
          f"{r['flops'] / 1e9:>11.3f} {mfu:>7.1%} {r['compile_s']:>10.1f}", flush=True)
  if len(rows) > 1:
    first, last = rows[0], rows[-1]
    print(f"memory growth N={first['frames']} -> {last['frames']}: temps x"
          f"{last['xla_temp_bytes'] / max(first['xla_temp_bytes'], 1):.1f} for frames x{last['frames'] / first['frames']:.0f} "
          f"(linear would be x{last['frames'] / first['frames']:.0f}); step time x{last['step_s'] / first['step_s']:.1f}")
  if not run["scaling"]:
    return
  frames, batch = (2, 2) if a.quick else (8, 8)
  print(f"\nscaling: N={frames}, global batch {batch} scenes, CPU devices in subprocesses")
  base = None
  for d in device_list:
    env = dict(os.environ, JAX_NUM_CPU_DEVICES=str(d), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, __file__, "--child", str(d), str(frames), str(batch)],
                         env=env, capture_output=True, text=True)
    if out.returncode:
      print(out.stderr[-2000:])
      raise SystemExit(1)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    base = base or r["step_s"]
    print(f"  {d} devices: {r['step_s']:.4f} s/step, speed-up x{base / r['step_s']:.2f} vs 1 device")


if __name__ == "__main__":
  main()
