"""Relighting baselines and the held-out scoring: colour transfer against its defining
property (the foreground's per-channel moments become the reference's), conditioning
against raymaps computed view by view, group PSNR against a numpy PSNR."""
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from relight import baselines, conditioning, heldout, raymap
from relight import vae as vae_lib
from relight.unet import host_init


def _views(rng, n=3, size=16):
  images = rng.uniform(0.2, 0.6, (n, size, size, 3))
  masks = np.zeros((n, size, size))
  masks[:, 4:12, 3:13] = 1.0
  images[masks == 0] = 0.0
  return images, masks


def test_color_transfer_matches_reference_foreground_moments():
  rng = np.random.default_rng(0)
  images, masks = _views(rng)
  images[2] *= 0.5  # darker view; no clipping needed to match the reference
  out = baselines.color_transfer(images, masks, reference=0)
  fg = masks > 0.5
  ref = images[0][fg[0]]
  for k in (1, 2):
    px = out[k][fg[k]]
    np.testing.assert_allclose(px.mean(0), ref.mean(0), atol=1e-9)
    np.testing.assert_allclose(px.std(0), ref.std(0), atol=1e-9)
    np.testing.assert_array_equal(out[k][~fg[k]], images[k][~fg[k]])  # background untouched
  np.testing.assert_array_equal(out[0], images[0])


def test_color_transfer_leaves_empty_foreground_views_alone():
  rng = np.random.default_rng(1)
  images, masks = _views(rng)
  masks[1] = 0.0
  out = baselines.color_transfer(images, masks, reference=0)
  np.testing.assert_array_equal(out[1], images[1])
  assert np.all(np.isfinite(out))


def test_conditioning_equals_per_view_raymaps_and_vae_means():
  cfg = vae_lib.VAEConfig(channels=(8, 8), norm_groups=8, mid_attention=False)
  vae = host_init(lambda: vae_lib.KLAutoencoder(cfg, rngs=nnx.Rngs(0)), seed=0)
  rng = np.random.default_rng(2)
  b, n, size = 2, 3, 8
  inputs = rng.uniform(-1, 1, (b, n, size, size, 3)).astype(np.float32)
  c2w = np.tile(np.eye(4, dtype=np.float32), (b, n, 1, 1))
  c2w[..., :3, 3] = rng.normal(size=(b, n, 3)) + np.array([0, 0, 3.0])
  k = np.tile(np.array([[10, 0, 4], [0, 10, 4], [0, 0, 1]], np.float32), (b, n, 1, 1))
  out = conditioning.build(vae, jnp.asarray(inputs), jnp.asarray(c2w), jnp.asarray(k), 0.5)
  assert out["cond_latents"].shape == (b, n, 4, 4, 8)
  for i in range(b):
    want_rays = raymap.raymaps(jnp.asarray(c2w[i]), jnp.asarray(k[i]), (4, 4), (size, size), 0)
    np.testing.assert_allclose(out["raymaps"][i], want_rays, atol=1e-6)
    mean, _ = vae.encode(jnp.asarray(inputs[i]))
    np.testing.assert_allclose(out["cond_latents"][i], 0.5 * mean, atol=1e-5)
  ref = np.asarray(out["reference_map"])
  assert np.all(ref[:, 0] == 1) and np.all(ref[:, 1:] == 0)


def test_group_psnr_scores_non_reference_views_only():
  rng = np.random.default_rng(3)
  targets = rng.uniform(-1, 1, (2, 3, 8, 8, 3))
  relit = targets + rng.normal(0, 0.1, targets.shape)
  relit[:, 0] = -targets[:, 0]  # the reference is not scored
  groups = heldout.HeldoutGroups(inputs=relit, targets=targets, masks=np.ones((2, 3, 8, 8)),
                                 camera_to_world=None, intrinsics=None, names=["a", "b"],
                                 material_classes=["standard", "shiny"])
  got = heldout.group_psnr(relit, groups)
  unit = lambda x: np.clip((x + 1) / 2, 0, 1)
  mse = np.mean((unit(relit[:, 1:]) - unit(targets[:, 1:])) ** 2, axis=(2, 3, 4))
  np.testing.assert_allclose(got, np.mean(-10 * np.log10(mse), axis=1), rtol=1e-5)


def test_oracle_affine_recovers_an_affine_recolouring_and_is_least_squares():
  rng = np.random.default_rng(3)
  images, masks = _views(rng)
  scale, offset = np.array([0.5, 1.2, 0.8]), np.array([0.1, -0.05, 0.2])
  targets = np.where(masks[..., None] > 0.5, images * scale + offset, images)
  np.testing.assert_allclose(baselines.oracle_affine(images, targets, masks), np.clip(targets, 0, 1), atol=1e-9)
  # On noisy targets, no other affine map of a channel does better (the normal equations hold).
  noisy = np.clip(targets + rng.normal(0, 0.05, targets.shape), 0, 1)
  fit = baselines.oracle_affine(images, noisy, masks)
  fg = masks[1] > 0.5
  x, y, f = images[1][fg][:, 0], noisy[1][fg][:, 0], fit[1][fg][:, 0]
  residual = y - f
  assert abs(residual.sum()) < 1e-8 and abs((residual * x).sum()) < 1e-8


def test_oracle_gain_recovers_a_blockwise_shading():
  rng = np.random.default_rng(4)
  images, masks = _views(rng)
  gain = rng.uniform(0.5, 1.5, (3, 4, 4, 3))  # 4 x 4 cells of 4 px
  shading = np.repeat(np.repeat(gain, 4, axis=1), 4, axis=2)
  targets = np.where(masks[..., None] > 0.5, images * shading, images)
  out = baselines.oracle_gain(images, targets, masks, cell=4)
  np.testing.assert_allclose(out, np.clip(targets, 0, 1), atol=1e-9)


def test_low_passed_change_is_scipys_masked_gaussian_of_the_change():
  """cond + (G * (m d)) / (G * m) inside a binary mask, relit outside; G scipy's Gaussian
  with zero padding, on a non-square image so rows and columns cannot be swapped."""
  from scipy import ndimage
  rng = np.random.default_rng(3)
  relit, cond = rng.uniform(-1, 1, (2, 2, 20, 27, 3))
  masks = (rng.uniform(size=(2, 20, 27)) > 0.3).astype(np.float64)
  for sigma in (0.7, 2.0, 3.0):
    out = np.asarray(conditioning.low_passed_change(relit, cond, masks, sigma))
    change = relit - cond
    for v in range(2):
      blur = lambda x: ndimage.gaussian_filter(x, sigma, mode="constant", truncate=4.0)
      smooth = np.stack([blur(change[v, ..., c] * masks[v]) for c in range(3)], -1) / blur(masks[v])[..., None]
      want = np.where(masks[v][..., None] > 0, cond[v] + smooth, relit[v])
      np.testing.assert_allclose(out[v], want, atol=2e-6)


def test_low_passed_change_keeps_a_constant_change_and_handles_empty_masks():
  rng = np.random.default_rng(4)
  cond = rng.uniform(-1, 1, (16, 16, 3))
  masks = np.zeros((16, 16))
  masks[3:9, 5:14] = 1.0
  shift = np.array([0.2, -0.1, 0.05])
  out = np.asarray(conditioning.low_passed_change(cond + shift, cond, masks, 3.0))
  np.testing.assert_allclose(out, cond + shift, atol=1e-5)  # the mask's border does not dim it
  relit = rng.uniform(-1, 1, (16, 16, 3))
  empty = np.asarray(conditioning.low_passed_change(relit, cond, np.zeros((16, 16)), 3.0))
  assert np.all(np.isfinite(empty))
  np.testing.assert_allclose(empty, relit, atol=1e-6)  # nothing to smooth: the relit view as it was
  np.testing.assert_array_equal(np.asarray(conditioning.low_passed_change(relit, cond, masks, 0.0)),
                                relit.astype(np.float32))
