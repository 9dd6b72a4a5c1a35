"""The LLVM level a trainer's step program compiles at, by the work the run will do.

XLA:CPU at -O0 compiles a program in a third to two thirds of the time, and the code it
makes runs slower. A run of few steps (every test, a resumed run's last steps) pays less
in run time than it saves in compile time, so a trainer lowers its step, reads XLA's cost
estimate of it, and compiles at -O0 when the steps it will run add up to at most a FLOP
count at which that still pays. The count is each trainer's own (`relight.train`,
`nerfcast.compile_options`): -O0 slows a matmul-bound UNet step far less than nerfcast's
gathers and elementwise work, whose loops LLVM then no longer vectorises. Other backends
keep their defaults.
"""
from __future__ import annotations

import math

O0 = {"xla_backend_optimization_level": 0}


def lowered_flops(lowered) -> float:
  """XLA's FLOP estimate of a `jax.stages.Lowered` program (inf when it gives none)."""
  cost = lowered.cost_analysis()
  if isinstance(cost, (list, tuple)):  # one entry per program on some jax versions
    cost = cost[0] if cost else None
  return float((cost or {}).get("flops", math.inf))


def small_run_options(platform: str, flops_per_run: float, runs: int, max_flops: float) -> dict | None:
  """O0 for a CPU program run `runs` times at `flops_per_run` when that adds up to at most
  `max_flops`; None (the defaults) otherwise."""
  if platform == "cpu" and flops_per_run * max(runs, 0) <= max_flops:
    return dict(O0)
  return None


def compile_for_run(lowered, platform: str, runs: int, max_flops: float):
  """`lowered` compiled at the level small_run_options picks for `runs` runs of its cost.
  The options add to those the program was jitted with."""
  options = small_run_options(platform, lowered_flops(lowered), runs, max_flops)
  return lowered.compile(compiler_options=options)
