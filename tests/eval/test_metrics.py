"""PSNR / SSIM against scikit-image (an independent float64 implementation)."""
import numpy as np
import pytest
from skimage import data
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from eval import metrics

PHOTOS = ("astronaut", "coffee", "chelsea")


def sk_ssim(a, b):
  return structural_similarity(
      a.astype(np.float64), b.astype(np.float64), data_range=1.0, channel_axis=-1,
      gaussian_weights=True, sigma=1.5, use_sample_covariance=False)


def photo(name):
  """A 256x256 crop (one shape for all photos: one jit compile) of a skimage photograph."""
  img = getattr(data, name)().astype(np.float32) / 255.0
  return img[:256, -256:]


def distorted(img, seed):
  rng = np.random.default_rng(seed)
  noisy = img * 0.9 + 0.05 + rng.normal(0, 0.04, img.shape)
  return np.clip(noisy, 0, 1).astype(np.float32)


@pytest.fixture(scope="module")
def photo_pairs():
  return {n: (photo(n), distorted(photo(n), i)) for i, n in enumerate(PHOTOS)}


@pytest.mark.parametrize("name", PHOTOS)
def test_ssim_matches_skimage_on_photographs(photo_pairs, name):
  a, b = photo_pairs[name]
  ours = float(metrics.ssim(b, a))
  assert abs(ours - sk_ssim(b, a)) < 1e-5
  assert 0.3 < ours < 0.99  # a real distortion, not a trivial case


def test_ssim_matches_skimage_on_random_near_constant_and_constant():
  rng = np.random.default_rng(1)
  cases = {
      "random": (rng.random((37, 53, 3)), rng.random((37, 53, 3))),
      "correlated": None,
      "near_constant": (0.9 + rng.normal(0, 1e-3, (37, 53, 3)),
                        0.9 + rng.normal(0, 1e-3, (37, 53, 3))),
      "constant_offset": (np.full((37, 53, 3), 0.7), np.full((37, 53, 3), 0.693)),
      "dark": (rng.random((37, 53, 3)) * 1e-3, rng.random((37, 53, 3)) * 1e-3),
  }
  x = rng.random((37, 53, 3))
  cases["correlated"] = (x, np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1))
  for name, (a, b) in cases.items():
    a, b = a.astype(np.float32), b.astype(np.float32)
    assert abs(float(metrics.ssim(a, b)) - sk_ssim(a, b)) < 1e-5, name


def test_ssim_large_constant_image_mean_is_accurate():
  # a single float32 reduction over 512^2*3 equal terms drifts by >1e-5: guards image_mean.
  a = np.full((512, 512, 3), 0.7, np.float32)
  b = np.full((512, 512, 3), 0.693, np.float32)
  x, y, c1 = 0.7, float(np.float32(0.693)), 1e-4
  exact = (2 * x * y + c1) / (x * x + y * y + c1)  # contrast term is exactly 1
  assert abs(float(metrics.ssim(a, b)) - exact) < 2e-6


def test_ssim_identity_symmetry_and_valid_map_size():
  rng = np.random.default_rng(2)
  a = rng.random((3, 256, 256, 3)).astype(np.float32)
  b = rng.random((3, 256, 256, 3)).astype(np.float32)
  np.testing.assert_allclose(metrics.ssim(a, a), 1.0, atol=1e-6)
  np.testing.assert_allclose(metrics.ssim(a, b), metrics.ssim(b, a), atol=1e-7)
  assert metrics.ssim_map(a[:1, :30, :41], b[:1, :30, :41]).shape == (1, 20, 31, 3)


def test_batched_equals_per_image(photo_pairs):
  a = np.stack([p[0] for p in photo_pairs.values()])
  b = np.stack([p[1] for p in photo_pairs.values()])
  batch_ssim, batch_psnr = metrics.ssim(b, a), metrics.psnr(b, a)
  for i in range(len(a)):
    assert abs(float(batch_ssim[i]) - float(metrics.ssim(b[i], a[i]))) < 1e-6
    assert abs(float(batch_psnr[i]) - float(metrics.psnr(b[i], a[i]))) < 1e-4


@pytest.mark.parametrize("name", PHOTOS)
def test_psnr_matches_skimage(photo_pairs, name):
  a, b = photo_pairs[name]
  ref = peak_signal_noise_ratio(a.astype(np.float64), b.astype(np.float64), data_range=1.0)
  assert abs(float(metrics.psnr(b, a)) - ref) < 1e-4


def test_psnr_analytic_and_capped():
  a = np.zeros((1, 8, 8, 3), np.float32)
  np.testing.assert_allclose(metrics.psnr(a + 0.1, a), 20.0, atol=1e-4)  # mse 1e-2
  assert float(metrics.psnr(a, a)[0]) == pytest.approx(100.0)           # floor 1e-10
  cfg = metrics.MetricConfig(max_value=2.0)
  np.testing.assert_allclose(metrics.psnr(a + 0.1, a, cfg), 20.0 + 20 * np.log10(2), atol=1e-4)


def test_masked_psnr_ignores_background():
  rng = np.random.default_rng(3)
  gt = rng.random((2, 16, 16, 3)).astype(np.float32)
  pred = gt.copy()
  mask = np.zeros((2, 16, 16), np.float32)
  mask[:, 4:12, 4:12] = 1
  pred[:, 4:12, 4:12] += 0.05       # foreground error: mse 2.5e-3 -> 26.02 dB
  pred[:, :2] = 1 - pred[:, :2]     # large background error must not count
  np.testing.assert_allclose(metrics.masked_psnr(pred, gt, mask), 10 * np.log10(1 / 2.5e-3),
                             atol=1e-3)
  assert float(metrics.psnr(pred, gt)[0]) < 20


def test_shape_errors():
  a = np.zeros((1, 16, 16, 3), np.float32)
  with pytest.raises(ValueError, match="differs"):
    metrics.ssim(a, np.zeros((1, 16, 17, 3), np.float32))
  with pytest.raises(ValueError, match="smaller than"):
    metrics.ssim(a[:, :8], a[:, :8])
