"""Work-precision of the relight samplers: DDIM vs DPM-Solver++(2M).

Two problems:
  gaussian: x0 ~ N(mu, s^2) per element (D values); the exact denoiser is
    closed form, so errors are against both a 1000-step reference solution
    and the exact ODE flow.
  unet: a tiny randomly initialised multiview UNet with guidance 3 (what a
    sampler costs per NFE on this CPU); errors against a 1000-step DPM++
    reference run (`--quick`: 200 steps).
Error: RMS of the final sample minus the reference. Seconds: wall time of one
solve after compilation (gaussian: best of 5) (UNet: a jitted guided evaluation per step driven by a
Python loop, so every step count reuses one compile).

  python bench/bench_relight_sampler.py [--quick] [--plot out.png]
"""
import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eval import platforms
from relight import sampling
from relight import schedule as sched
from relight.unet import MultiviewUNet, UNetConfig, host_init


def gaussian_rows(schedule, steps_list, ref_steps, dim, num_views):
  mu, s = 0.7, 0.3
  x_init = jnp.asarray(np.random.default_rng(0).normal(size=(dim,)), jnp.float32)
  denoise = sampling.gaussian_x0_denoiser(mu, s)

  def run(name, steps):
    p = sampling.plan(schedule, num_views, name, steps)
    fn = jax.jit(lambda x: sampling.solve(denoise, x, p, final_denoise=False))
    fn(x_init).block_until_ready()
    secs = []
    for _ in range(5):  # best of 5: these solves take microseconds to milliseconds
      t0 = time.perf_counter()
      out = np.asarray(fn(x_init).block_until_ready(), np.float64)
      secs.append(time.perf_counter() - t0)
    secs = min(secs)
    exact = sampling.gaussian_flow(np.asarray(x_init, np.float64), p.alpha[0], p.sigma[0],
                                   p.alpha[-1], p.sigma[-1], mu, s)
    return out, exact, secs

  reference, _, _ = run("dpmpp2m", ref_steps)
  rows = []
  for name in sampling.SAMPLERS:
    for steps in steps_list:
      out, exact, secs = run(name, steps)
      rows.append(dict(problem="gaussian", sampler=name, steps=steps, nfe=steps, seconds=secs,
                       err_ref=float(np.sqrt(np.mean((out - reference) ** 2))),
                       err_exact=float(np.sqrt(np.mean((out - exact) ** 2)))))
  return rows


def unet_rows(schedule, steps_list, ref_steps, num_views, size, guidance):
  cfg = UNetConfig(channels=(32, 64), attention_levels=(True, True), num_res_blocks=1)
  unet = host_init(lambda: MultiviewUNet(cfg, rngs=nnx.Rngs(0)), seed=0)
  rng = np.random.default_rng(1)
  shape = (1, num_views, size, size)
  cond = jnp.asarray(rng.normal(size=shape + (8,)), jnp.float32)
  rays = jnp.asarray(rng.normal(size=shape + (6,)), jnp.float32)
  ref = jnp.zeros(shape + (1,)).at[:, 0].set(1.0)
  x_init = jax.random.normal(jax.random.key(0), cond.shape)

  @nnx.jit
  def step(unet, x, x0_prev, row):
    denoise = sampling.make_guided_denoiser(unet, cond, rays, ref, guidance, schedule.prediction)
    x0 = denoise(x, *row[:3])
    return sampling.solver_update(x, x0, x0_prev, row), x0

  def run(name, steps):
    rows = sampling.plan_arrays(sampling.plan(schedule, num_views, name, steps))
    x, x0_prev = x_init, jnp.zeros_like(x_init)
    t0 = time.perf_counter()
    for i in range(rows[0].shape[0]):
      x, x0_prev = step(unet, x, x0_prev, tuple(r[i] for r in rows))
    x.block_until_ready()
    return np.asarray(x, np.float64), time.perf_counter() - t0

  run("ddim", 1)  # compile
  reference, ref_secs = run("dpmpp2m", ref_steps)
  out_rows = []
  for name in sampling.SAMPLERS:
    for steps in steps_list:
      out, secs = run(name, steps)
      out_rows.append(dict(problem="unet", sampler=name, steps=steps, nfe=steps + 1, seconds=secs,
                           err_ref=float(np.sqrt(np.mean((out - reference) ** 2))),
                           err_exact=float("nan")))
  return out_rows, ref_secs


def print_table(rows):
  print(f"{'problem':9s} {'sampler':8s} {'steps':>5s} {'NFE':>5s} {'seconds':>9s} "
        f"{'err_vs_ref':>11s} {'err_vs_exact':>12s} {'ddim/dpm err':>12s}")
  by_key = {(r["problem"], r["sampler"], r["steps"]): r for r in rows}
  for r in rows:
    ddim = by_key.get((r["problem"], "ddim", r["steps"]))
    ratio = ddim["err_ref"] / r["err_ref"] if r["sampler"] == "dpmpp2m" and r["err_ref"] > 0 else None
    print(f"{r['problem']:9s} {r['sampler']:8s} {r['steps']:5d} {r['nfe']:5d} {r['seconds']:9.4f} "
          f"{r['err_ref']:11.3e} {r['err_exact']:12.3e} "
          f"{'' if ratio is None else f'{ratio:12.1f}'}")


def plot(rows, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, 2, figsize=(10, 4))
  for ax, problem in zip(axes, ("gaussian", "unet")):
    for name in sampling.SAMPLERS:
      sel = [r for r in rows if r["problem"] == problem and r["sampler"] == name]
      if sel:
        ax.loglog([r["nfe"] for r in sel], [r["err_ref"] for r in sel], "o-", label=name)
    ax.set(title=problem, xlabel="NFE", ylabel="RMS error vs reference")
    ax.legend()
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  print(f"wrote {path}")


def main():
  platforms.skip_absent_tpu()  # eval.platforms: no libtpu start-up errors on a CPU box
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  parser.add_argument("--quick", action="store_true", help="few step counts, small reference")
  parser.add_argument("--plot", help="write a work-precision plot (png) here")
  parser.add_argument("--guidance", type=float, default=3.0)
  args = parser.parse_args()
  schedule = sched.NoiseSchedule()  # v-prediction, zero terminal SNR, log(N) shift
  num_views = 3
  if args.quick:
    steps_list, ref_steps, unet_steps, unet_ref, size = [5, 10, 20], 1000, [5, 10], 100, 8
  else:
    steps_list, ref_steps, unet_steps, unet_ref, size = [5, 10, 20, 50, 100], 1000, [
        5, 10, 20, 50], 1000, 8
  print(f"schedule: {schedule}; N = {num_views}; jax {jax.__version__} on {jax.default_backend()}")
  rows = gaussian_rows(schedule, steps_list, ref_steps, 4096, num_views)
  urows, ref_secs = unet_rows(schedule, unet_steps, unet_ref, num_views, size, args.guidance)
  print(f"gaussian reference: {ref_steps} DPM++ steps; unet reference: {unet_ref} DPM++ steps "
        f"({ref_secs:.1f} s), guidance {args.guidance}, {num_views} views of {size}x{size} latents")
  print_table(rows + urows)
  if args.plot:
    plot(rows + urows, args.plot)


if __name__ == "__main__":
  main()
