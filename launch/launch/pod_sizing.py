"""TPU pod sizing from the relight sizing report (relight.sizing JSON).

The report gives, for one compiled denoiser train step on a simulated mesh,
the per-device memory split into the train state (arguments: params, EMA,
Adam moments, batch) and temporaries (activations), and FLOPs per step. This
picks the smallest slice whose chips hold the state (divided by the fsdp
factor) plus one scene's temporaries with headroom, and a per-host batch.
It is an estimate: CPU compilation uses CPU attention kernels and no remat,
so temporaries are an upper bound of what a TPU step needs.

  python -m launch.pod_sizing sizing.json [--chip v5p] [--global-batch 64] [--headroom 0.8]
"""
from __future__ import annotations

import argparse
import json
import math
import sys

# HBM per chip (GiB), chips per host, peak bf16 TFLOP/s per chip.
CHIPS = {
    "v4": (32, 4, 275), "v5e": (16, 4, 197), "v5p": (95, 4, 459), "v6e": (32, 4, 918),
}
SLICES = (4, 8, 16, 32, 64, 128, 256, 512, 1024)


def plan(report: dict, *, chip: str = "v5p", global_batch: int = 64, headroom: float = 0.8,
         mfu: float = 0.4) -> dict:
  hbm, chips_per_host, tflops = CHIPS[chip]
  budget = hbm * 2 ** 30 * headroom
  mem = report["per_device_memory"]
  per_scene_temp = mem["temp_size_in_bytes"] / max(1, report["per_device_batch"])
  state = report["state_bytes_total"]
  candidates = []
  for chips in SLICES:
    for fsdp in (1, 2, 4, 8, 16, 32, 64):
      if fsdp > chips or chips % fsdp:
        continue
      per_chip_scenes = global_batch / chips
      if per_chip_scenes < 1 or not float(per_chip_scenes).is_integer():
        continue
      need = state / fsdp + per_chip_scenes * per_scene_temp
      if need <= budget:
        candidates.append((chips, fsdp, need, int(per_chip_scenes)))
  if not candidates:
    return {"chip": chip, "fits": False, "reason": (
        f"one scene's activations ({per_scene_temp / 2 ** 30:.1f} GiB) plus the sharded state exceed "
        f"{headroom:.0%} of {hbm} GiB on every slice up to {SLICES[-1]} chips: use remat / bf16 "
        f"activations or fewer frames per scene")}
  chips, fsdp, need, per_chip = min(candidates, key=lambda c: (c[0], c[1]))
  flops = report["flops_per_step"] / report["global_batch_scenes"] * global_batch
  step_s = flops / (chips * tflops * 1e12 * mfu)
  return {"chip": chip, "fits": True, "slice": f"{chip}-{chips}", "chips": chips, "hosts": math.ceil(chips / chips_per_host),
          "mesh": {"data": chips // fsdp, "fsdp": fsdp}, "global_batch": global_batch,
          "per_host_batch": per_chip * min(chips, chips_per_host), "per_chip_bytes": int(need),
          "hbm_bytes": hbm * 2 ** 30, "est_step_seconds_at_mfu": round(step_s, 3), "assumed_mfu": mfu}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("report", help="relight sizing JSON (python -m relight.cli size ...)")
  p.add_argument("--chip", default="v5p", choices=sorted(CHIPS))
  p.add_argument("--global-batch", type=int, default=64)
  p.add_argument("--headroom", type=float, default=0.8)
  a = p.parse_args(argv)
  with open(a.report) as f:
    report = json.load(f)
  print(json.dumps(plan(report, chip=a.chip, global_batch=a.global_batch, headroom=a.headroom), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
