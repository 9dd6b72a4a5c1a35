"""Image metrics in JAX: PSNR (full and masked) and SSIM, batched and jitted.

Conventions (all explicit, see `MetricConfig`):
* Images are float arrays [B, H, W, C] (or [H, W, C]) with values in [0, max_value].
* PSNR = -10 log10(MSE / max_value^2), MSE averaged over pixels and channels of each image.
  An exact match would be +inf; MSE is floored at `mse_floor` (default 1e-10, i.e. PSNR is
  capped at 100 dB for max_value 1) so that means over images stay finite and documented.
* SSIM as mip-NeRF / camp_zipnerf compute it: separable 11-tap Gaussian (sigma 1.5), k1 0.01,
  k2 0.03, "valid" filtering (no padding: the output is (H-10) x (W-10)), the map averaged over
  pixels and channels. This equals scikit-image's
  `structural_similarity(a, b, data_range=1, channel_axis=-1, gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False)`: skimage filters with mode='reflect' and then crops (win-1)//2
  pixels from each border, which leaves exactly the valid region.
"""
import dataclasses

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class MetricConfig:
  """Conventions for PSNR and SSIM. Frozen so it can be a static jit argument."""
  max_value: float = 1.0
  mse_floor: float = 1e-10
  ssim_filter_size: int = 11
  ssim_filter_sigma: float = 1.5
  ssim_k1: float = 0.01
  ssim_k2: float = 0.03

  def as_dict(self) -> dict:
    return dataclasses.asdict(self)


DEFAULT = MetricConfig()


def _batched(x):
  """[H,W,C] -> [1,H,W,C]; [B,H,W,C] unchanged. Returns (array, was_single)."""
  x = jnp.asarray(x)
  if x.ndim == 3:
    return x[None], True
  if x.ndim != 4:
    raise ValueError(f"expected an image [H,W,C] or a batch [B,H,W,C], got shape {x.shape}")
  return x, False


def _pair(pred, gt, ssim_config=None):
  """Batches, checks and casts a (pred, gt) pair. Returns (pred, gt, was_single)."""
  pred, single = _batched(pred)
  gt, _ = _batched(gt)
  _check_same_shape(pred, gt)
  if ssim_config is not None:
    _check_filter_fits(pred, ssim_config)
  return pred.astype(jnp.float32), gt.astype(jnp.float32), single


def mse_to_psnr(mse, max_value=1.0):
  """PSNR in dB from a mean squared error (any shape)."""
  return 10.0 * jnp.log10(max_value**2 / mse)


@jax.jit(static_argnames=("config",))
def _psnr(pred, gt, config):
  mse = image_mean((pred - gt) ** 2)
  return mse_to_psnr(jnp.maximum(mse, config.mse_floor), config.max_value)


def psnr(pred, gt, config: MetricConfig = DEFAULT):
  """PSNR of each image over the full frame. pred, gt: [B,H,W,C] -> [B] (or [H,W,C] -> [])."""
  pred, gt, single = _pair(pred, gt)
  out = _psnr(pred, gt, config)
  return out[0] if single else out


@jax.jit(static_argnames=("config",))
def _masked_psnr(pred, gt, mask, config):
  weight = mask[..., None].astype(pred.dtype)
  n_channels = pred.shape[-1]
  sq_err = jnp.sum(weight * (pred - gt) ** 2, axis=(1, 2, 3))
  count = jnp.sum(weight, axis=(1, 2, 3)) * n_channels
  # An empty mask has no defined error: the host-side callers reject it before getting here
  # (eval.protocol.evaluate_arrays); here it yields the capped PSNR, not a division by zero.
  mse = sq_err / jnp.maximum(count, 1.0)
  return mse_to_psnr(jnp.maximum(mse, config.mse_floor), config.max_value)


def masked_psnr(pred, gt, mask, config: MetricConfig = DEFAULT):
  """PSNR over the pixels where mask is set. mask: [B,H,W] in [0,1] (soft masks weight pixels).

  Returns [B] (or [] for a single image).
  """
  pred, gt, single = _pair(pred, gt)
  mask = jnp.asarray(mask, jnp.float32)
  if mask.ndim == 2:
    mask = mask[None]
  if mask.shape != pred.shape[:3]:
    raise ValueError(f"mask shape {mask.shape} does not match images {pred.shape[:3]}")
  out = _masked_psnr(pred, gt, mask, config)
  return out[0] if single else out


def gaussian_taps(size: int, sigma: float):
  """Normalised 1D Gaussian filter of `size` taps centred on the middle tap."""
  half = (size - 1) / 2
  t = jnp.arange(size, dtype=jnp.float32) - half
  taps = jnp.exp(-0.5 * (t / sigma) ** 2)
  return taps / jnp.sum(taps)


def _separable_blur(z, taps):
  """Valid separable blur of every channel. z: [B,H,W,K] -> [B,H-n+1,W-n+1,K].

  Written as sums of shifted slices: XLA fuses them into a couple of passes. On CPU this is
  ~30x faster than a depthwise convolution (measured at 512^2), and exact in the same way.
  """
  n = taps.shape[0]
  for axis in (1, 2):
    length = z.shape[axis] - n + 1
    acc = 0.0
    for k in range(n):
      acc = acc + taps[k] * jax.lax.slice_in_dim(z, k, k + length, axis=axis)
    z = acc
  return z


@jax.jit(static_argnames=("config",))
def _ssim_map(pred, gt, config):
  taps = gaussian_taps(config.ssim_filter_size, config.ssim_filter_sigma)
  # Second moments are computed about each image's global mean (per channel): SSIM's
  # variances are shift-invariant, and centring avoids the float32 cancellation of
  # E[x^2] - E[x]^2 that would otherwise cost ~1e-5 on bright, nearly flat images.
  pred_mean = jnp.mean(pred, axis=(1, 2), keepdims=True)
  gt_mean = jnp.mean(gt, axis=(1, 2), keepdims=True)
  pred_c, gt_c = pred - pred_mean, gt - gt_mean
  moments = jnp.concatenate([pred_c, gt_c, pred_c**2, gt_c**2, pred_c * gt_c], axis=-1)
  mu_pc, mu_gc, e_pp, e_gg, e_pg = jnp.split(_separable_blur(moments, taps), 5, axis=-1)
  mu_p, mu_g = mu_pc + pred_mean, mu_gc + gt_mean  # the taps sum to one
  var_p = jnp.maximum(0.0, e_pp - mu_pc**2)
  var_g = jnp.maximum(0.0, e_gg - mu_gc**2)
  cov = e_pg - mu_pc * mu_gc
  # Cauchy-Schwarz holds exactly; clip round-off so |cov| <= sqrt(var_p var_g).
  cov = jnp.sign(cov) * jnp.minimum(jnp.sqrt(var_p * var_g), jnp.abs(cov))
  c1 = (config.ssim_k1 * config.max_value) ** 2
  c2 = (config.ssim_k2 * config.max_value) ** 2
  numer = (2 * mu_p * mu_g + c1) * (2 * cov + c2)
  denom = (mu_p**2 + mu_g**2 + c1) * (var_p + var_g + c2)
  return numer / denom


def ssim_map(pred, gt, config: MetricConfig = DEFAULT):
  """Per-pixel SSIM map, [B,H,W,C] -> [B, H-s+1, W-s+1, C] with s = filter size."""
  pred, gt, single = _pair(pred, gt, config)
  out = _ssim_map(pred, gt, config)
  return out[0] if single else out


def image_mean(x):
  """Mean over [H, W, C] of [B, H, W, C] -> [B], one axis at a time.

  A single float32 reduction over ~1e6 nearly equal terms drifts by ~1e-5 (measured on a
  constant SSIM map); reducing rows, then columns, then channels keeps each partial sum short.
  """
  return jnp.mean(jnp.mean(jnp.mean(x, axis=2), axis=1), axis=-1)


_image_mean = jax.jit(image_mean)


def ssim(pred, gt, config: MetricConfig = DEFAULT):
  """Mean SSIM of each image (over valid pixels and channels). [B,H,W,C] -> [B]."""
  pred, gt, single = _pair(pred, gt, config)
  # Two jitted calls on purpose: compiled as one, XLA fuses the whole map into the mean's
  # reduction loops and the CPU path runs ~2x slower (measured on 8 images of 512^2).
  out = _image_mean(_ssim_map(pred, gt, config))
  return out[0] if single else out


def _check_same_shape(a, b):
  if a.shape != b.shape:
    raise ValueError(f"prediction shape {a.shape} differs from ground truth {b.shape}")


def _check_filter_fits(x, config):
  if min(x.shape[1], x.shape[2]) < config.ssim_filter_size:
    raise ValueError(
        f"image {x.shape[1]}x{x.shape[2]} is smaller than the {config.ssim_filter_size}-tap "
        "SSIM filter")


def image_metrics(pred, gt, *, lpips: bool = True) -> dict:
  """Per-image PSNR, SSIM (and LPIPS-alex) of [B, H, W, 3] in [0, 1] (clipped to it first).

  Returns {"psnr", "ssim"(, "lpips")}: numpy [B]. The one place stages score images outside
  eval's CLI (nerfcast's periodic test views, the relight quality bench).
  """
  import numpy as np
  from eval import lpips as lpips_lib  # lazily: it loads network weights
  pred, gt = np.clip(pred, 0, 1).astype(np.float32), np.clip(gt, 0, 1).astype(np.float32)
  out = {"psnr": np.asarray(psnr(pred, gt)), "ssim": np.asarray(ssim(pred, gt))}
  if lpips:
    out["lpips"] = np.asarray(lpips_lib.lpips(pred, gt))
  return out
