"""Bench: PSNR + SSIM + LPIPS on N images, our batched jitted path vs a per-image loop.

Baseline (same process, same images): for each image, scikit-image
`structural_similarity(..., gaussian_weights=True, sigma=1.5, use_sample_covariance=False)` and
`peak_signal_noise_ratio`, plus one LPIPS call per image (our jitted LPIPS: there is no torch
here, so the LPIPS part of the baseline is the same network called image by image).
Ours: `eval.protocol.evaluate_arrays` under the "full" protocol without 8-bit rounding (so both
paths see identical inputs), batched in chunks. Compilation is timed separately (warm-up).

  python bench/bench_eval_metrics.py            # 36 images of 512x512 (the issue's figure)
  python bench/bench_eval_metrics.py --quick    # 4 images of 128x128, seconds
  flock /tmp/bench.lock python bench/bench_eval_metrics.py   # on a shared machine
"""
import argparse
import time

import numpy as np
from skimage import data
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from eval import platforms
from eval import lpips as lpips_lib
from eval import protocol as protocol_lib


def make_images(n, size, seed=0):
  """n (gt, pred) pairs cut from skimage photographs, pred = gt with blur-free noise/tint."""
  rng = np.random.default_rng(seed)
  photos = [getattr(data, k)().astype(np.float32) / 255 for k in ("astronaut", "coffee", "chelsea")]
  gts, preds = [], []
  for i in range(n):
    photo = photos[i % len(photos)]
    reps = (-(-size // photo.shape[0]) + 1, -(-size // photo.shape[1]) + 1, 1)
    tiled = np.tile(photo, reps)
    y, x = rng.integers(0, tiled.shape[0] - size), rng.integers(0, tiled.shape[1] - size)
    gt = tiled[y:y + size, x:x + size]
    pred = np.clip(gt * rng.uniform(0.9, 1.1, 3) + rng.normal(0, rng.uniform(0.01, 0.08), gt.shape),
                   0, 1)
    gts.append(gt)
    preds.append(pred.astype(np.float32))
  return np.stack(preds), np.stack(gts)


def baseline(pred, gt, lpips_cfg):
  out = {"psnr": [], "ssim": [], "lpips": []}
  t = {"psnr": 0.0, "ssim": 0.0, "lpips": 0.0}
  for p, g in zip(pred, gt):
    t0 = time.perf_counter()
    out["ssim"].append(structural_similarity(
        p, g, data_range=1.0, channel_axis=-1, gaussian_weights=True, sigma=1.5,
        use_sample_covariance=False))
    t1 = time.perf_counter()
    out["psnr"].append(peak_signal_noise_ratio(g, p, data_range=1.0))
    t2 = time.perf_counter()
    out["lpips"].append(float(lpips_lib.lpips(p, g, lpips_cfg)))
    t3 = time.perf_counter()
    t["ssim"] += t1 - t0
    t["psnr"] += t2 - t1
    t["lpips"] += t3 - t2
  return {k: np.array(v) for k, v in out.items()}, t


def main():
  platforms.skip_absent_tpu()  # eval.platforms: no libtpu start-up errors on a CPU box
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--quick", action="store_true", help="4 images of 128x128")
  ap.add_argument("--n", type=int, default=36)
  ap.add_argument("--size", type=int, default=512)
  ap.add_argument("--lpips", choices=("alex", "vgg"), default="alex")
  ap.add_argument("--chunk", type=int, default=8, help="images per jitted SSIM/PSNR call")
  ap.add_argument("--repeats", type=int, default=2, help="timed runs of each path (best kept)")
  args = ap.parse_args()
  n, size = (4, 128) if args.quick else (args.n, args.size)
  pred, gt = make_images(n, size)
  protocol = protocol_lib.get_protocol("full", quantize_8bit=False, chunk=args.chunk,
                                       lpips=lpips_lib.LPIPSConfig(net=args.lpips))
  print(f"{n} images of {size}x{size}, LPIPS-{args.lpips}, chunk {args.chunk}")

  t0 = time.perf_counter()
  protocol_lib.evaluate_arrays(pred, gt, None, protocol)            # compile + first run
  protocol_lib.evaluate_arrays(pred, gt, None, protocol, with_lpips=False)
  lpips_lib.lpips(pred[0], gt[0], protocol.lpips).block_until_ready()  # baseline's LPIPS shape
  print(f"warm-up (compile + one run): {time.perf_counter() - t0:.2f} s")

  ours_s = base_s = ours_nolpips_s = np.inf
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    ours = protocol_lib.evaluate_arrays(pred, gt, None, protocol)
    ours_s = min(ours_s, time.perf_counter() - t0)
    t0 = time.perf_counter()
    protocol_lib.evaluate_arrays(pred, gt, None, protocol, with_lpips=False)
    ours_nolpips_s = min(ours_nolpips_s, time.perf_counter() - t0)
    t0 = time.perf_counter()
    base, run_parts = baseline(pred, gt, protocol.lpips)
    if time.perf_counter() - t0 < base_s:
      base_s, parts = time.perf_counter() - t0, run_parts

  per = {k: np.array([r[k] for r in ours["per_image"]]) for k in ("psnr", "ssim", "lpips")}
  print(f"agreement: max |dSSIM| {np.abs(per['ssim'] - base['ssim']).max():.2e}, "
        f"max |dPSNR| {np.abs(per['psnr'] - base['psnr']).max():.2e} dB, "
        f"max |dLPIPS| {np.abs(per['lpips'] - base['lpips']).max():.2e}")
  print(f"baseline per-image loop : {base_s:8.3f} s  ({1e3 * base_s / n:.1f} ms/image; "
        f"skimage SSIM {parts['ssim']:.2f} s, skimage PSNR {parts['psnr']:.3f} s, "
        f"per-image LPIPS {parts['lpips']:.2f} s)")
  print(f"ours batched jitted     : {ours_s:8.3f} s  ({1e3 * ours_s / n:.1f} ms/image)")
  print(f"speed-up (baseline / ours): {base_s / ours_s:.2f}x")
  base_nolpips = parts["ssim"] + parts["psnr"]
  print(f"SSIM+PSNR only: skimage loop {base_nolpips:.3f} s, ours {ours_nolpips_s:.3f} s, "
        f"speed-up {base_nolpips / ours_nolpips_s:.2f}x")


if __name__ == "__main__":
  main()
