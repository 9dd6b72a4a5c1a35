"""KL autoencoder: shapes, KL against its closed form, latent scale, training signal."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

import relight_tiny
from relight import losses
from relight import train
from relight import vae as vae_lib
from relight.unet import host_init

CFG = vae_lib.VAEConfig(channels=(16, 16, 32, 32), num_res_blocks=1, norm_groups=8)


@pytest.fixture(scope="module")
def vae():
  return host_init(lambda: vae_lib.KLAutoencoder(CFG, rngs=nnx.Rngs(0)), seed=0)


@pytest.fixture(scope="module")
def images():
  """Smooth colour images in [-1, 1]: gradients plus a disc."""
  yy, xx = np.mgrid[0:32, 0:32] / 31.0
  out = []
  for k in range(4):
    disc = ((xx - 0.3 - 0.1 * k) ** 2 + (yy - 0.5) ** 2 < 0.05).astype(float)
    out.append(np.stack([xx, yy * (k / 3), disc], -1) * 2 - 1)
  return np.asarray(out, np.float32)


def test_encode_decode_shapes_and_downsampling(vae, images):
  mean, logvar = nnx.eval_shape(lambda m, x: m.encode(x), vae, jnp.asarray(images))
  assert mean.shape == logvar.shape == (4, 4, 4, 8)  # 32 / 8, 8 channels
  assert nnx.eval_shape(lambda m, z: m.decode(z), vae, mean).shape == images.shape
  assert CFG.downsampling == 8
  with pytest.raises(ValueError, match="divisible by 8"):
    vae.encode(jnp.zeros((1, 20, 32, 3)))


def test_three_levels_downsample_by_four():
  """The CPU-scale layout: 64 px -> 16 x 16 latents; the factor follows the level count."""
  cfg = vae_lib.VAEConfig(channels=(8, 16, 16), norm_groups=8, mid_attention=False)
  assert cfg.downsampling == 4
  model = nnx.eval_shape(lambda: vae_lib.KLAutoencoder(cfg, rngs=nnx.Rngs(0)))
  mean, _ = nnx.eval_shape(lambda m, x: m.encode(x), model, jnp.zeros((2, 64, 64, 3)))
  assert mean.shape == (2, 16, 16, 8)
  assert nnx.eval_shape(lambda m, z: m.decode(z), model, mean).shape == (2, 64, 64, 3)
  with pytest.raises(ValueError, match="divisible by 4"):
    nnx.eval_shape(lambda m, x: m.encode(x), model, jnp.zeros((1, 30, 32, 3)))


def test_paper_gin_builds_sds_autoencoder_layout():
  """gin_configs/relight/paper.gin, read as the trainer reads it: 512 px images to 64 x 64 x 8
  latents and back (the paper's layout), traced abstractly (no parameter allocated)."""
  paper = train.configs_from_gin(train.GIN_DIR / "paper.gin")
  assert paper["image_size"] == 512
  model = nnx.eval_shape(lambda: vae_lib.KLAutoencoder(paper["vae"], rngs=nnx.Rngs(0)))
  mean, logvar = nnx.eval_shape(lambda m, x: m.encode(x), model, jnp.zeros((1, 512, 512, 3)))
  assert mean.shape == logvar.shape == (1, 64, 64, 8)
  assert nnx.eval_shape(lambda m, z: m.decode(z), model, mean).shape == (1, 512, 512, 3)
  # The denoiser's latents are the autoencoder's.
  assert paper["unet"].latent_channels == paper["vae"].latent_channels


def test_kl_matches_closed_form_and_logvar_is_bounded():
  rng = np.random.default_rng(0)
  mean, logvar = rng.normal(size=(2, 3, 3, 8)), rng.normal(size=(2, 3, 3, 8))
  sd = np.exp(0.5 * logvar)
  want = np.sum(np.log(1 / sd) + (sd ** 2 + mean ** 2) / 2 - 0.5, axis=(1, 2, 3))
  np.testing.assert_allclose(vae_lib.kl_to_standard_normal(mean, logvar), want, rtol=1e-5)
  # Monte Carlo check of the same KL for one example.
  z = mean[0] + sd[0] * rng.normal(size=(20000,) + mean[0].shape)
  log_q = -0.5 * (((z - mean[0]) / sd[0]) ** 2 + logvar[0] + np.log(2 * np.pi))
  log_p = -0.5 * (z ** 2 + np.log(2 * np.pi))
  mc = np.mean(np.sum(log_q - log_p, axis=(1, 2, 3)))
  assert abs(mc - want[0]) < 0.05 * want[0]
  assert vae_lib.LOGVAR_RANGE[1] < 88  # exp(logvar) stays finite in float32


def test_latent_scale_gives_unit_std(vae, images):
  scale = vae_lib.measure_latent_scale(vae, images, jax.random.key(0), batch_size=2)
  mean, logvar = vae_lib.encode_jit(vae, jnp.asarray(images))
  assert np.all(np.asarray(logvar) <= vae_lib.LOGVAR_RANGE[1])
  z = vae_lib.sample_posterior(mean, logvar, jax.random.key(7))
  assert abs(np.std(np.asarray(z) * scale) - 1.0) < 0.05
  with pytest.raises(ValueError, match="no images"):
    vae_lib.measure_latent_scale(vae, images[:0], jax.random.key(0))


@pytest.mark.slow
def test_vae_loss_decreases_and_gradients_are_finite(images):
  model = host_init(lambda: vae_lib.KLAutoencoder(CFG, rngs=nnx.Rngs(0)), seed=3)
  opt = nnx.Optimizer(model, optax.adam(2e-3), wrt=nnx.Param)

  @nnx.jit
  def step(model, opt, x, rng):
    (loss, stats), grads = nnx.value_and_grad(
        lambda m: losses.vae_loss(m, x, rng, kl_weight=1e-4), has_aux=True)(model)
    opt.update(model, grads)
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
    return loss, stats, finite

  x = jnp.asarray(images)
  history = []
  for i in range(25):
    loss, stats, finite = step(model, opt, x, jax.random.key(i))
    assert bool(finite) and np.isfinite(float(loss))
    history.append(float(stats["l1"]))
  assert np.mean(history[-5:]) < 0.7 * np.mean(history[:3]), history
  assert set(stats) == {"loss", "l1", "kl"}


def test_vae_stage_lpips_term_is_evals_lpips(vae, images):
  # The trainer's VAE step with the optional LPIPS term: its "lpips" statistic is eval's
  # LPIPS (public, chunked entry point) of the step's own reconstruction, and the loss is
  # L1 + kl_weight * KL + weight * LPIPS. Gradients flow through the frozen AlexNet.
  from eval import lpips as lpips_lib
  from relight import train
  graph, params, rest = train.split_params(vae)
  tx = train.optimizer(1.0)
  weight, kl_weight = 0.5, 1e-3
  fns = train.StepFns(None, None, graph, rest, tx, None, None, 0.9, kl_weight, 0.1, jnp.float32,
                      vae_lpips_weight=weight, vae_lpips_net="alex",
                      vae_lpips_params=jax.tree.map(jnp.asarray, lpips_lib.load_params("alex")))
  state = {"vae": train.init_part(params, tx), "step": jnp.zeros((), jnp.int32)}
  batch = {"inputs": jnp.asarray(images[None, :2]), "targets": jnp.asarray(images[None, 2:])}
  rng = jax.random.PRNGKey(3)
  new_state, stats = relight_tiny.jit_step(fns.vae_step)(state, batch, rng, jnp.float32(1e-3))
  recon, mean, logvar = nnx.merge(graph, params, rest)(jnp.asarray(images), rng)
  expected_lpips = float(jnp.mean(lpips_lib.lpips((np.asarray(recon) + 1) / 2, (images + 1) / 2)))
  assert expected_lpips > 0.01  # an untrained VAE's reconstruction is far off
  np.testing.assert_allclose(float(stats["lpips"]), expected_lpips, rtol=1e-4)
  l1 = float(jnp.mean(jnp.abs(recon - images)))
  kl = float(jnp.mean(vae_lib.kl_to_standard_normal(mean, logvar)) / mean[0].size)
  np.testing.assert_allclose(float(stats["loss"]), l1 + kl_weight * kl + weight * expected_lpips, rtol=1e-4)
  assert np.isfinite(float(stats["grad_norm"])) and float(stats["grad_norm"]) > 0
  # Off by default: no "lpips" statistic, a smaller loss.
  plain = train.StepFns(None, None, graph, rest, tx, None, None, 0.9, kl_weight, 0.1, jnp.float32)
  _, plain_stats = relight_tiny.jit_step(plain.vae_step)(state, batch, rng, jnp.float32(1e-3))
  assert "lpips" not in plain_stats
  np.testing.assert_allclose(float(plain_stats["loss"]), l1 + kl_weight * kl, rtol=1e-4)


def test_vae_lpips_needs_large_enough_images(tmp_path):
  from relight import train
  with pytest.raises(ValueError, match="image_size >= 16"):
    train.train(tmp_path / "run", dataset=str(tmp_path), stages=[], vae_stage={"steps": 1},
                image_size=8, vae_lpips_weight=0.1)
