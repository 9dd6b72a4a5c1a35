"""TPU slice names: topologies (v5p:4x4x4) and gcloud accelerator types (v5p-128).

Light (no jax import), so launchers and planners can read and check slice names.
"""
from __future__ import annotations

import dataclasses
import math
import re

# TPU generations: (name in topology names, gcloud accelerator-type prefix, TensorCores
# counted per chip in the accelerator type, chips per host, topology rank).
TPU_KINDS = {
    "v4": ("v4", "v4", 2, 4, 3), "v5p": ("v5p", "v5p", 2, 4, 3),
    "v5e": ("v5e", "v5litepod", 1, 4, 2), "v6e": ("v6e", "v6e", 1, 4, 2),
}
# Peak dense bf16 FLOP/s of one chip (Google Cloud's TPU system-architecture pages): the
# compute-bound floor of a step's time, FLOPs per chip / peak, where the compiler gives none.
PEAK_BF16_FLOPS = {"v4": 275e12, "v5p": 459e12, "v5e": 197e12, "v6e": 918e12}
# HBM bandwidth of one chip, bytes/s (same pages): the memory-bound floor, bytes accessed / bandwidth.
HBM_BYTES_PER_SECOND = {"v4": 1200e9, "v5p": 2765e9, "v5e": 819e9, "v6e": 1640e9}


def roofline_seconds(kind: str, flops: float, bytes_accessed: float) -> float:
  """A step's floor on one chip of `kind`: the slower of its FLOPs at the bf16 peak and its
  bytes at the HBM bandwidth (the compiler's per-chip counts; collectives not included)."""
  return max(flops / PEAK_BF16_FLOPS[kind], bytes_accessed / HBM_BYTES_PER_SECOND[kind])
# The usual slice shapes by chip count (3-D tori for v4/v5p, 2-D for v5e/v6e).
SHAPES_3D = {4: "2x2x1", 8: "2x2x2", 16: "2x2x4", 32: "2x4x4", 64: "4x4x4", 128: "4x4x8",
             256: "4x8x8", 512: "8x8x8", 1024: "8x8x16", 2048: "8x16x16", 4096: "16x16x16"}
SHAPES_2D = {1: "1x1", 4: "2x2", 8: "2x4", 16: "4x4", 32: "4x8", 64: "8x8", 128: "8x16", 256: "16x16"}


@dataclasses.dataclass(frozen=True)
class Target:
  """A TPU slice: generation, topology (chips per dimension) and names for it."""
  kind: str
  shape: str

  @property
  def chips(self) -> int:
    return math.prod(int(d) for d in self.shape.split("x"))

  @property
  def topology(self) -> str:  # jax.experimental.topologies' name
    return f"{TPU_KINDS[self.kind][0]}:{self.shape}"

  @property
  def accelerator_type(self) -> str:  # gcloud's --accelerator-type
    _, prefix, cores, _, _ = TPU_KINDS[self.kind]
    return f"{prefix}-{self.chips * cores}"

  @property
  def hosts(self) -> int:
    return max(1, self.chips // TPU_KINDS[self.kind][3])


def parse_target(name: str) -> Target:
  """'v5p:4x4x4' (topology) or 'v5p-128' / 'v5litepod-64' / 'v6e-64' (accelerator type)."""
  text = str(name).strip().lower()
  aliases = {"v5litepod": "v5e", "v5lite": "v5e", "v6": "v6e"}
  m = re.fullmatch(r"([a-z0-9]+):(\d+(?:x\d+)+)", text)
  if m:
    kind, shape = aliases.get(m[1], m[1]), m[2]
    rank = TPU_KINDS.get(kind, (0, 0, 0, 0, 0))[4]
    if kind in TPU_KINDS and len(shape.split("x")) == rank:
      return Target(kind, shape)
  m = re.fullmatch(r"([a-z0-9]+)-(\d+)", text)
  if m and aliases.get(m[1], m[1]) in TPU_KINDS:
    kind = aliases.get(m[1], m[1])
    _, _, cores, _, rank = TPU_KINDS[kind]
    shapes = SHAPES_3D if rank == 3 else SHAPES_2D
    chips, rest = divmod(int(m[2]), cores)
    if not rest and chips in shapes:
      return Target(kind, shapes[chips])
  raise ValueError(f"unknown TPU target {name!r}: give a topology such as v5p:4x4x4, v5e:8x8, v6e:8x8 "
                   f"or an accelerator type such as v5p-128, v5litepod-64, v6e-64 "
                   f"(generations: {', '.join(TPU_KINDS)})")
