"""TPU pod sizing from the relight sizing report (relight.sizing JSON).

A report made by the TPU compiler (`relight.cli size --target v5p:2x2x1 ...`) is
read as it is (`tpu_plan`): its per-chip peak, FLOPs and the compiler's step-time
estimate hold on any slice of that chip with the same fsdp factor and scenes per
chip, and the compiler itself refuses a step that does not fit the chip's HBM. The
table below then gives only the HBM for the headroom check and chips per host.

A CPU report (simulated mesh, no --target) gives, for one compiled denoiser train step,
the per-device memory split into the train state (arguments: params, EMA,
Adam moments, batch) and temporaries (activations), and FLOPs per step. This
picks the smallest slice whose chips hold the state (divided by the fsdp
factor) plus one scene's temporaries with headroom, and a per-host batch.
It is an estimate: CPU compilation uses CPU attention kernels and no remat,
so temporaries are an upper bound of what a TPU step needs.

  python -m launch.pod_sizing sizing.json [--chip v5p] [--global-batch 64] [--headroom 0.8]
  python -m launch.pod_sizing --table relight/checkpoints/sizing_paper_v5p_*.json [--chips 64]
"""
from __future__ import annotations

import argparse
import json
import math
import sys

# HBM per chip (GiB), chips per host, peak bf16 TFLOP/s per chip (relight.topology's).
_HBM_GIB = {"v4": 32, "v5e": 16, "v5p": 95, "v6e": 32}


def _chips_table() -> dict:
  from relight.topology import PEAK_BF16_FLOPS, TPU_KINDS
  return {k: (hbm, TPU_KINDS[k][3], PEAK_BF16_FLOPS[k] / 1e12) for k, hbm in _HBM_GIB.items()}


CHIPS = _chips_table()
SLICES = (4, 8, 16, 32, 64, 128, 256, 512, 1024)


def tpu_plan(report: dict, *, chips: int | None = None, headroom: float = 0.8) -> dict:
  """The slice plan of a TPU-compiler report, scaled to `chips` (default: the compiled slice).

  per_chip_batch is the report's scenes per group of `views` chips (a scene's frames split
  over 'views'); the global batch is per_chip_batch x chips / views."""
  from relight.topology import SHAPES_2D, SHAPES_3D, TPU_KINDS, Target, parse_target
  target = parse_target(report["target"])
  hbm, chips_per_host, _ = CHIPS[target.kind]
  chips = chips or report["chips"]
  fsdp, per_chip = report["mesh"]["fsdp"], report["per_device_batch"]
  views = report["mesh"].get("views", 1)
  shapes = SHAPES_3D if TPU_KINDS[target.kind][4] == 3 else SHAPES_2D
  name = (f"{chips} x {target.kind} ({Target(target.kind, shapes[chips]).accelerator_type})" if chips in shapes
          else f"{chips} x {target.kind}")
  mesh = {"data": chips // (fsdp * views), "fsdp": fsdp}
  if views > 1:
    mesh["views"] = views
  out = {"chip": target.kind, "source": "tpu compiler", "compiled_for": report["target"], "chips": chips,
         "slice": name, "hosts": max(1, chips // chips_per_host), "frames": report["frames"],
         "remat": bool(report["unet_config"].get("remat")), "mesh": mesh, "views": views,
         "per_chip_batch": per_chip, "scenes_per_chip": per_chip / views,
         "global_batch": per_chip * chips // views, "hbm_bytes": hbm * 2 ** 30,
         "compile_seconds": report.get("compile_seconds")}
  if chips % (fsdp * views):
    return dict(out, fits=False, reason=f"fsdp={fsdp} x views={views} does not divide {chips} chips")
  if report.get("fits") is False:
    return dict(out, fits=False, per_chip_bytes=report.get("needed_bytes"),
                reason="the TPU compiler ran out of HBM compiling the step")
  need = report["per_device_memory"]["peak_estimate_bytes"]
  from relight.topology import roofline_seconds
  flops, moved = report.get("flops_per_device"), report.get("bytes_accessed_per_device")
  roofline = roofline_seconds(target.kind, flops, moved) if flops and moved else None
  out.update(per_chip_bytes=need, est_step_seconds=report.get("est_step_seconds"),
             roofline_step_seconds=roofline, flops_per_chip=flops)
  if need > hbm * 2 ** 30 * headroom:
    return dict(out, fits=False, reason=f"peak {need / 2 ** 30:.1f} GiB per chip is over {headroom:.0%} "
                                        f"of the chip's {hbm} GiB")
  return dict(out, fits=True)


def table(reports: list[dict], *, chips: int | None = None, headroom: float = 0.8) -> str:
  """Markdown table, one row per TPU report: stage frames, sharding, per-chip peak, fits, times."""
  rows = ["| slice | frames | sharding | remat | scenes/chip | per-chip peak GiB | fits? | est. step s "
          "(compiler) | roofline step s | compile s |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  plans = sorted((tpu_plan(r, chips=chips, headroom=headroom) for r in reports),
                 key=lambda q: (q["chip"], q["frames"], q["mesh"]["fsdp"], q["views"], q["remat"]))
  fmt = lambda x, f: "-" if x is None else format(x, f)
  for q in plans:
    peak = q.get("per_chip_bytes")
    sharding = " ".join(f"{k}={v}" for k, v in q["mesh"].items())
    rows.append(f"| {q['slice']} | {q['frames']} | {sharding} | "
                f"{'yes' if q['remat'] else 'no'} | {q['scenes_per_chip']:g} | "
                f"{fmt(peak and peak / 2 ** 30, '.2f')} | {'yes' if q['fits'] else 'no'} | "
                f"{fmt(q.get('est_step_seconds'), '.3g')} | {fmt(q.get('roofline_step_seconds'), '.3g')} | "
                f"{fmt(q['compile_seconds'], '.0f')} |")
  return "\n".join(rows)


def plan(report: dict, *, chip: str = "v5p", global_batch: int = 64, headroom: float = 0.8,
         mfu: float = 0.4, chips: int | None = None) -> dict:
  """A TPU report's own plan (tpu_plan), or a search over slices for a CPU report."""
  if "target" in report:
    return tpu_plan(report, chips=chips, headroom=headroom)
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
  p.add_argument("reports", nargs="+", help="relight sizing JSON (python -m relight.cli size ...)")
  p.add_argument("--chip", default="v5p", choices=sorted(CHIPS), help="CPU reports: the chip to plan for")
  p.add_argument("--global-batch", type=int, default=64, help="CPU reports: scenes per step")
  p.add_argument("--chips", type=int, default=None, help="TPU reports: scale to a slice of this many chips")
  p.add_argument("--headroom", type=float, default=0.8)
  p.add_argument("--table", action="store_true", help="TPU reports: one markdown table")
  a = p.parse_args(argv)
  reports = []
  for path in a.reports:
    try:
      with open(path) as f:
        reports.append(json.load(f))
    except (OSError, ValueError) as err:
      print(f"error: {path}: not a readable sizing report ({err})", file=sys.stderr)
      return 2
  if a.table:
    cpu = [path for path, r in zip(a.reports, reports) if "target" not in r]
    if cpu:
      print(f"error: --table takes TPU-compiler reports (relight.cli size --target); not: {cpu}", file=sys.stderr)
      return 2
    print(table(reports, chips=a.chips, headroom=a.headroom))
    return 0
  for r in reports:
    print(json.dumps(plan(r, chip=a.chip, global_batch=a.global_batch, headroom=a.headroom, chips=a.chips),
                     indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
