"""Trainer step functions on the real tiny UNet and VAE: the decoder fine-tuning stage
changes the decoder alone, the UNet's EMA warms up from its own first step, and the
residual loss diffuses target - cond."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import relight_tiny
from relight import losses, schedule, train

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
  new, metrics = jax.jit(fns.decoder_step)(state, batch, jax.random.key(0), jnp.float32(1e-2), jnp.int32(0))
  assert np.isfinite(float(metrics["loss"]))
  for part in ("params", "ema"):
    assert _leaves_equal(new["vae"][part]["encoder"], state["vae"][part]["encoder"])
    assert not _leaves_equal(new["vae"][part]["decoder"], state["vae"][part]["decoder"])
  assert _leaves_equal(new["unet"], state["unet"])
  # The decoder's EMA restarts its warm-up: at stage step 0 it moves 90% of the way.
  p0 = jax.tree.leaves(state["vae"]["ema"]["decoder"])[0]
  p1 = jax.tree.leaves(new["vae"]["params"]["decoder"])[0]
  np.testing.assert_allclose(jax.tree.leaves(new["vae"]["ema"]["decoder"])[0], 0.1 * p0 + 0.9 * p1, rtol=1e-5, atol=1e-7)


def test_unet_ema_warms_up_from_the_first_denoiser_step(setup):
  fns, state, batch = setup
  new, _ = jax.jit(fns.denoiser_step)(state, batch, jax.random.key(1), jnp.float32(1e-2), jnp.float32(1.0))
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
