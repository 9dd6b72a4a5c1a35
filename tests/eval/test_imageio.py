"""Image IO round trips and sRGB transfer against the IEC 61966-2-1 formulas."""
import numpy as np
import pytest

from eval import imageio
from eval.errors import InputError


def test_png_16_bit_and_alpha_roundtrip(tmp_path):
  x = np.random.default_rng(0).random((9, 11, 4)).astype(np.float32)
  imageio.write_png(tmp_path / "a.png", x, bits=16)
  y = imageio.read_image(tmp_path / "a.png")
  assert y.shape == x.shape
  np.testing.assert_allclose(y, x, atol=1 / 65535)  # straight alpha is kept, not premultiplied
  imageio.write_png(tmp_path / "b.png", x[..., :3], bits=8)
  np.testing.assert_allclose(imageio.read_image(tmp_path / "b.png"), x[..., :3], atol=0.5 / 255 + 1e-6)


def test_exr_keeps_hdr(tmp_path):
  x = np.random.default_rng(1).random((5, 6, 3)).astype(np.float32)
  x[0, 0] = 1e5  # an HDR sun: beyond half floats, stored as float32
  imageio.write_exr(tmp_path / "a.exr", x)
  y = imageio.read_image(tmp_path / "a.exr")
  np.testing.assert_allclose(y, x, rtol=1e-6)


def test_srgb_formulas():
  x = np.linspace(0, 1, 1001)
  ref_lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
  np.testing.assert_allclose(imageio.srgb_to_linear(x), ref_lin, atol=1e-12)
  np.testing.assert_allclose(imageio.linear_to_srgb(imageio.srgb_to_linear(x)), x, atol=1e-9)


def test_refuses_non_finite_and_leaves_nothing(tmp_path):
  x = np.zeros((4, 4, 3), np.float32)
  x[1, 1] = np.nan
  with pytest.raises(ValueError, match="non-finite"):
    imageio.write_exr(tmp_path / "bad.exr", x)
  assert list(tmp_path.iterdir()) == []


def test_corrupt_and_missing(tmp_path):
  (tmp_path / "c.png").write_bytes(b"not a png at all")
  with pytest.raises(InputError, match="c.png"):
    imageio.read_image(tmp_path / "c.png")
  with pytest.raises(InputError, match="does not exist"):
    imageio.read_image(tmp_path / "missing.png")
