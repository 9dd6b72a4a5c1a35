"""Deterministic image files on top of eval.imageio.

OpenImageIO stamps every EXR header with the wall-clock `capDate`, so two
renders of the same seed would differ in bytes. We write through
eval.imageio into a temporary path, pin that 19-byte date to a fixed value
(same length, so the header stays valid) and rename into place atomically.
(Request to eval: an option to pass a fixed DateTime to write_exr.)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from eval import imageio
from eval.atomic import atomic_path

_CAPDATE = b"capDate\x00string\x00\x13\x00\x00\x00"
FIXED_DATE = b"1970:01:01 00:00:00"


def write_exr(path, image) -> None:
  """eval.imageio.write_exr with a fixed capDate (byte-identical reruns)."""
  with atomic_path(path) as tmp:
    imageio.write_exr(tmp, image)
    k = Path(tmp).read_bytes().find(_CAPDATE)
    if k >= 0:
      start = k + len(_CAPDATE)
      with open(tmp, "r+b") as f:
        f.seek(start)
        f.write(FIXED_DATE)


def write_linear_and_srgb(root: Path, png_rel: str, exr_rel: str, rgb: np.ndarray, png_bits: int = 8) -> None:
  """A linear render as sRGB PNG (clipped) and linear EXR."""
  imageio.write_image(Path(root) / png_rel, rgb, color_space="linear", bits=png_bits)
  write_exr(Path(root) / exr_rel, rgb)
