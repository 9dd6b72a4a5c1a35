"""Image files: 8/16-bit PNG (sRGB-encoded) and float EXR (linear), via OpenImageIO.

Conventions
* Integer images are returned as float32 in [0, 1]; EXR as stored (linear, may exceed 1).
* Arrays are [H, W, C] with C in {1, 3, 4}; alpha is straight (not premultiplied).
* Writes are atomic (temporary file + rename).
"""
from pathlib import Path

import numpy as np

from eval.atomic import atomic_path
from eval.errors import InputError

_INT_TYPES = {8: "uint8", 16: "uint16"}


def _oiio():
  import OpenImageIO as oiio  # imported lazily: metrics-only users never pay for it
  return oiio


def image_size(path) -> tuple[int, int]:
  """(height, width) of an image file without decoding its pixels."""
  inp = _open(path)
  spec = inp.spec()
  inp.close()
  return spec.height, spec.width


def _why(path) -> str:
  msg = _oiio().geterror().strip()  # always retrieve, so OIIO holds no stale error
  if not Path(path).exists():
    return "file does not exist"
  return msg or "unreadable or corrupt image"


def _open(path):
  """Opens for reading with straight (unassociated) alpha, as PNG stores it."""
  oiio = _oiio()
  config = oiio.ImageSpec()
  config.attribute("oiio:UnassociatedAlpha", 1)
  inp = oiio.ImageInput.open(str(path), config)
  if inp is None:
    raise InputError(path, f"cannot open image ({_why(path)})")
  return inp


def read_image(path) -> np.ndarray:
  """Reads an image file. Returns float32 [H, W, C]."""
  oiio = _oiio()
  inp = _open(path)
  try:
    pixels = inp.read_image(format=oiio.FLOAT)
    if pixels is None:
      raise InputError(path, f"cannot decode image ({oiio.geterror().strip() or 'corrupt data'})")
  finally:
    inp.close()
  pixels = np.asarray(pixels, dtype=np.float32)
  if pixels.ndim == 2:
    pixels = pixels[..., None]
  return pixels


def srgb_to_linear(x):
  """sRGB EOTF (IEC 61966-2-1). Works on numpy or jax arrays in [0, 1]."""
  xp = _xp(x)
  return xp.where(x <= 0.04045, x / 12.92, ((xp.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x):
  """Inverse sRGB EOTF. Values above 1 (HDR) map above 1; clip before quantising."""
  xp = _xp(x)
  return xp.where(x <= 0.0031308, 12.92 * x,
                  1.055 * xp.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


def _xp(x):
  if isinstance(x, np.ndarray) or np.isscalar(x):
    return np
  import jax.numpy as jnp
  return jnp


def write_png(path, image, bits: int = 8) -> None:
  """Writes [H, W, C] floats in [0, 1] (already sRGB-encoded) as an 8/16-bit PNG."""
  image = np.asarray(image, dtype=np.float32)
  if bits not in _INT_TYPES:
    raise ValueError(f"{path}: PNG bit depth must be 8 or 16, got {bits}")
  if not np.all(np.isfinite(image)):
    raise ValueError(f"{path}: refusing to write non-finite pixels")
  scale = 255.0 if bits == 8 else 65535.0
  quantised = np.round(np.clip(image, 0.0, 1.0) * scale).astype(_INT_TYPES[bits])
  _write(path, quantised, "uint8" if bits == 8 else "uint16")


def write_exr(path, image) -> None:
  """Writes [H, W, C] linear floats as a half-float EXR (float32 where half overflows)."""
  image = np.asarray(image, dtype=np.float32)
  if not np.all(np.isfinite(image)):
    raise ValueError(f"{path}: refusing to write non-finite pixels")
  # half floats top out at 65504: HDR suns need full floats.
  fmt = "half" if np.max(np.abs(image), initial=0.0) < 6.0e4 else "float"
  _write(path, image, fmt)


def _write(path, pixels: np.ndarray, fmt: str) -> None:
  oiio = _oiio()
  if pixels.ndim == 2:
    pixels = pixels[..., None]
  h, w, c = pixels.shape
  type_desc = {"uint8": oiio.UINT8, "uint16": oiio.UINT16, "half": oiio.HALF, "float": oiio.FLOAT}[fmt]
  with atomic_path(path) as tmp:
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
      raise ValueError(f"{path}: no image writer for this file type ({oiio.geterror()})")
    spec = oiio.ImageSpec(w, h, c, type_desc)
    if c == 4:
      spec.alpha_channel = 3
      spec.attribute("oiio:UnassociatedAlpha", 1)  # our alpha is straight
    if fmt in ("half", "float"):
      spec.attribute("compression", "zip")
    if not out.open(str(tmp), spec):
      raise ValueError(f"{path}: cannot open for writing ({out.geterror()})")
    ok = out.write_image(np.ascontiguousarray(pixels))
    out.close()
    if not ok:
      raise ValueError(f"{path}: write failed ({out.geterror()})")


def write_image(path, image, *, color_space: str = "linear", bits: int = 8) -> None:
  """Writes a linear image by file type: EXR as is; PNG sRGB-encoded (alpha left linear)."""
  path = Path(path)
  if path.suffix.lower() == ".exr":
    write_exr(path, image)
    return
  image = np.asarray(image, dtype=np.float32)
  if color_space == "linear":
    rgb = linear_to_srgb(np.clip(image[..., :3], 0.0, None))
    image = np.concatenate([rgb, image[..., 3:]], axis=-1)
  write_png(path, image, bits=bits)
