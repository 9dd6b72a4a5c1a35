"""Trainer step functions on the real tiny UNet and VAE: the decoder fine-tuning stage
changes the decoder alone, the UNet's EMA warms up from its own first step, and the
residual loss diffuses target - cond; relit images composed in pixels; training at pure
noise; the pixel term of the decoded x0 prediction."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import relight_tiny
from relight import conditioning, losses, schedule, train

UNET, VAE = relight_tiny.TINY_UNET, relight_tiny.TINY_VAE


@pytest.fixture(scope="module")
def setup():
  unet, vae = train.build_models(UNET, VAE, seed=0)
  ug, up, ur = train.split_params(unet)
  vg, vp, vr = train.split_params(vae)
  tx = train.optimizer(1.0)
  state = {"vae": train.init_part(vp, tx), "unet": train.init_part(up, tx), "step": jnp.int32(50)}
  fns = train.StepFns(ug, ur, vg, vr, tx, tx, schedule.NoiseSchedule(), 0.999, 1e-6, 0.1, jnp.float32,
                      denoiser_start=50)
  rng = np.random.default_rng(0)
  b, n, s = 2, 2, 8
  c2w = np.tile(np.eye(4, dtype=np.float32), (b, n, 1, 1))
  c2w[..., 2, 3] = 3.0
  k = np.tile(np.array([[8, 0, 4], [0, 8, 4], [0, 0, 1]], np.float32), (b, n, 1, 1))
  batch = {"inputs": rng.uniform(-1, 1, (b, n, s, s, 3)).astype(np.float32),
           "targets": rng.uniform(-1, 1, (b, n, s, s, 3)).astype(np.float32),
           "camera_to_world": c2w, "intrinsics": k}
  return fns, state, jax.tree.map(jnp.asarray, batch)


def _leaves_equal(a, b):
  return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_decoder_stage_changes_the_decoder_alone(setup):
  fns, state, batch = setup
  new, metrics = relight_tiny.jit_step(fns.decoder_step)(state, batch, jax.random.key(0), jnp.float32(1e-2), jnp.int32(0))
  assert np.isfinite(float(metrics["loss"]))
  for part in ("params", "ema"):
    assert _leaves_equal(new["vae"][part]["encoder"], state["vae"][part]["encoder"])
    assert not _leaves_equal(new["vae"][part]["decoder"], state["vae"][part]["decoder"])
  assert _leaves_equal(new["unet"], state["unet"])
  # The decoder's EMA restarts its warm-up: at stage step 0 it moves 90% of the way.
  p0 = jax.tree.leaves(state["vae"]["ema"]["decoder"])[0]
  p1 = jax.tree.leaves(new["vae"]["params"]["decoder"])[0]
  np.testing.assert_allclose(jax.tree.leaves(new["vae"]["ema"]["decoder"])[0], 0.1 * p0 + 0.9 * p1, rtol=1e-5, atol=1e-7)


def test_vae_ema_decay_zero_keeps_the_vae_weights_themselves(setup, tmp_path):
  """train.vae_ema_decay: 0 makes the VAE's EMA (what the denoiser and the export use) its
  weights, in the VAE and the decoder stage; the default is the warm-up EMA (at step 50 of
  decay 0.999: min(0.999, 51 / 60) = 0.85), which the UNet keeps either way."""
  import dataclasses
  fns, state, batch = setup
  lr = jnp.float32(1e-2)
  for decay in (None, 0.0):
    f = dataclasses.replace(fns, vae_ema_decay=decay)
    vae_new, _ = relight_tiny.jit_step(f.vae_step)(state, batch, jax.random.key(0), lr)
    dec_new, _ = relight_tiny.jit_step(f.decoder_step)(state, batch, jax.random.key(0), lr, jnp.int32(5))
    for new, part, d in ((vae_new, None, 51 / 60), (dec_new, "decoder", 6 / 15)):
      pick = (lambda t: t) if part is None else (lambda t: t[part])
      ema, params, before = (jax.tree.leaves(pick(x)) for x in
                             (new["vae"]["ema"], new["vae"]["params"], state["vae"]["ema"]))
      for e, p, b in zip(ema, params, before):
        if decay == 0.0:
          np.testing.assert_array_equal(e, p)
        else:
          np.testing.assert_allclose(e, d * b + (1 - d) * p, rtol=1e-5, atol=1e-7)
      assert not _leaves_equal(params, before)  # the step trained them
  with pytest.raises(train.InputError, match="vae_ema_decay"):
    train.train(tmp_path / "run", dataset=tmp_path, stages=[], vae_ema_decay=1.0)


def test_unet_ema_warms_up_from_the_first_denoiser_step(setup):
  fns, state, batch = setup
  new, _ = relight_tiny.jit_step(fns.denoiser_step)(state, batch, jax.random.key(1), jnp.float32(1e-2), jnp.float32(1.0))
  before = jax.tree.leaves(state["unet"]["ema"])
  params = jax.tree.leaves(new["unet"]["params"])
  after = jax.tree.leaves(new["unet"]["ema"])
  # Global step 50 is the denoiser's step 0: decay (1 + 0) / (10 + 0) = 0.1, not min(0.999, 51 / 60).
  for e0, p, e1 in zip(before, params, after):
    np.testing.assert_allclose(e1, 0.1 * e0 + 0.9 * p, rtol=1e-5, atol=1e-7)


def test_residual_loss_diffuses_target_minus_cond():
  """With target == cond the residual target is zero: the loss equals the plain loss on zeros."""
  unet, _ = train.build_models(UNET, VAE, seed=0)
  rng = np.random.default_rng(2)
  b, n, h = 1, 2, 4
  cond = jnp.asarray(rng.normal(size=(b, n, h, h, 8)), jnp.float32)
  rays = jnp.asarray(rng.normal(size=(b, n, h, h, 6)), jnp.float32)
  ref = jnp.zeros((b, n, h, h, 1)).at[:, 0].set(1.0)
  batch = {"target_latents": cond, "cond_latents": cond, "raymaps": rays, "reference_map": ref}
  zeros = dict(batch, target_latents=jnp.zeros_like(cond))
  sched = schedule.NoiseSchedule()
  key = jax.random.key(3)
  residual, _ = losses.diffusion_loss(unet, batch, key, sched, drop_prob=0.0, residual=True)
  plain_zero, _ = losses.diffusion_loss(unet, zeros, key, sched, drop_prob=0.0)
  plain, _ = losses.diffusion_loss(unet, batch, key, sched, drop_prob=0.0)
  np.testing.assert_allclose(float(residual), float(plain_zero), rtol=1e-6)
  assert abs(float(residual) - float(plain)) > 1e-3


def _decode_each(vae, latents):
  """Brute force: every view decoded on its own, [B, N, h, w, C] -> [B, N, H, W, 3] numpy."""
  return np.stack([np.stack([np.asarray(vae.decode(z[None]))[0] for z in views]) for views in latents])


def test_compose_in_pixels_adds_the_decoded_change_to_the_inputs():
  _, vae = train.build_models(UNET, VAE, seed=0)
  rng = np.random.default_rng(4)
  b, n, h, scale = 1, 3, 4, 0.5
  z = jnp.asarray(rng.normal(size=(b, n, h, h, 8)), jnp.float32)
  cond = jnp.asarray(rng.normal(size=(b, n, h, h, 8)), jnp.float32)
  inputs = jnp.asarray(rng.uniform(-0.9, 0.9, (b, n, 2 * h, 2 * h, 3)), jnp.float32)
  got = conditioning.compose(vae, z, cond, inputs, scale, residual=True, pixel_residual=True)
  want = np.clip(np.asarray(inputs) + _decode_each(vae, (cond + z) / scale) - _decode_each(vae, cond / scale), -1, 1)
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
  # Latent residual: decode(cond + z); a zero sample in pixels returns the inputs exactly.
  latent = conditioning.compose(vae, z, cond, inputs, scale, residual=True, pixel_residual=False)
  np.testing.assert_allclose(np.asarray(latent), np.clip(_decode_each(vae, (cond + z) / scale), -1, 1), atol=1e-5)
  same = conditioning.compose(vae, jnp.zeros_like(z), cond, inputs, scale, residual=True, pixel_residual=True)
  np.testing.assert_allclose(np.asarray(same), np.asarray(inputs), atol=1e-6)


class _Recorder:
  """The real tiny UNet, called through: keeps the noise levels and outputs it saw."""

  def __init__(self, unet):
    self.unet, self.levels, self.outputs, self.inputs = unet, [], [], []

  def __call__(self, x_t, cond, rays, ref, t, **kwargs):
    out = self.unet(x_t, cond, rays, ref, t, **kwargs)
    self.levels.append(np.asarray(t))
    self.outputs.append(np.asarray(out))
    self.inputs.append(np.asarray(x_t))
    return out


def _latent_batch(rng, b=2, n=3, h=4):
  ref = jnp.zeros((b, n, h, h, 1)).at[:, 0].set(1.0)
  return {"target_latents": jnp.asarray(rng.normal(size=(b, n, h, h, 8)), jnp.float32),
          "cond_latents": jnp.asarray(rng.normal(size=(b, n, h, h, 8)), jnp.float32),
          "raymaps": jnp.asarray(rng.normal(size=(b, n, h, h, 6)), jnp.float32), "reference_map": ref}


def test_max_noise_fraction_trains_at_pure_noise():
  unet, _ = train.build_models(UNET, VAE, seed=0)
  batch, sched = _latent_batch(np.random.default_rng(5), b=16), schedule.NoiseSchedule()
  pure = float(sched.noise_level(np.array([1.0]), 3)[0])
  for fraction in (1.0, 0.0):
    rec = _Recorder(unet)
    losses.diffusion_loss(rec, batch, jax.random.key(6), sched, drop_prob=0.0, max_noise_fraction=fraction)
    levels = rec.levels[0].reshape(-1)
    at_pure = np.isclose(levels, pure, rtol=0, atol=1e-6)
    if fraction == 1.0:
      assert at_pure.all(), levels
      # zero terminal SNR: x_t is the noise alone, unit variance, uncorrelated with x0
      x_t = rec.inputs[0]
      assert abs(x_t.std() - 1.0) < 0.05
      assert abs(np.corrcoef(x_t.ravel(), np.asarray(batch["target_latents"]).ravel())[0, 1]) < 0.05
    else:
      assert not at_pure.any(), levels


def test_pixel_loss_is_the_decoded_x0_prediction_against_the_targets():
  """At t = 1 under v-prediction with zero terminal SNR, x0 = -v: the pixel term is the MSE of
  inputs + decode(cond - v) - decode(cond) against the targets over the non-reference views."""
  unet, vae = train.build_models(UNET, VAE, seed=0)
  rng = np.random.default_rng(7)
  batch, sched, scale = _latent_batch(rng, b=2, n=3), schedule.NoiseSchedule(), 0.5
  inputs = jnp.asarray(rng.uniform(-1, 1, (2, 3, 8, 8, 3)), jnp.float32)
  targets = jnp.asarray(rng.uniform(-1, 1, (2, 3, 8, 8, 3)), jnp.float32)
  rec = _Recorder(unet)
  pixel = {"vae": vae, "latent_scale": scale, "inputs": inputs, "targets": targets, "weight": 2.0,
           "pixel_residual": True}
  loss, stats = losses.diffusion_loss(rec, batch, jax.random.key(8), sched, drop_prob=0.0, residual=True,
                                      max_noise_fraction=1.0, pixel_loss=pixel)
  cond = np.asarray(batch["cond_latents"])
  x0 = -rec.outputs[0]
  images = np.clip(np.asarray(inputs) + _decode_each(vae, (cond + x0) / scale) - _decode_each(vae, cond / scale),
                   -1, 1)
  want = np.mean(np.square(images - np.asarray(targets))[:, 1:])
  np.testing.assert_allclose(float(stats["pixel_mse"]), want, rtol=1e-4)
  latent_only, _ = losses.diffusion_loss(unet, batch, jax.random.key(8), sched, drop_prob=0.0, residual=True,
                                         max_noise_fraction=1.0)
  np.testing.assert_allclose(float(loss), float(latent_only) + 2.0 * want, rtol=1e-4)
