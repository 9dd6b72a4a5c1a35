"""Multiview UNet: paper size, bf16 compute, the diffusion loss and its gradients."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from relight import losses
from relight import schedule as sched
from relight import train
from relight.unet import MultiviewUNet, UNetConfig, count_params, host_init

# Stable Diffusion 1.5's UNet has 859,520,964 parameters (4 in/out latent
# channels, 768-wide text context). Ours differs only in: conv_in over 23
# input channels, conv_out to 8 latent channels, and the pose-token encoder.
SD15_UNET_PARAMS = 859_520_964
OUR_DELTA = ((23 - 4) * 9 * 320            # conv_in kernel
             + (8 - 4) * (9 * 320 + 1)     # conv_out kernel and bias
             + (6 * 768 + 768)             # pose embed
             + 16 * 768                    # pose-token positions (4 x 4 grid)
             + (768 * 768 + 768))          # pose MLP


@pytest.mark.slow
def test_paper_config_is_sd15_sized_without_allocation():
  """gin_configs/relight/paper.gin (the one place the paper's sizes are written), read as the
  trainer reads it, builds SD1.5's UNet: the parameter count is SD1.5's, not a number of ours."""
  paper = train.configs_from_gin(train.GIN_DIR / "paper.gin")["unet"]
  assert count_params(paper) == SD15_UNET_PARAMS + OUR_DELTA


def _batch(rng, b, n, h=8, w=8, c=8):
  normal = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
  return {"target_latents": normal(b, n, h, w, c), "cond_latents": normal(b, n, h, w, c),
          "raymaps": normal(b, n, h, w, 6),
          "reference_map": jnp.zeros((b, n, h, w, 1)).at[:, 0].set(1.0)}


def test_diffusion_loss_weights_views_and_drops_references():
  """A stand-in denoiser: 0 on non-reference views, huge on the reference view."""
  seen = {}

  def fake_unet(x_t, cond, rays, ref, t, *, drop_reference, compute_dtype):
    seen["drop"], seen["t"] = drop_reference, t
    return jnp.where(ref > 0.5, 1e3, 0.0) * jnp.ones_like(x_t)

  batch = _batch(np.random.default_rng(0), 2000, 3, h=4, w=4)
  schedule = sched.NoiseSchedule(prediction="epsilon", zero_terminal_snr=False, logsnr_shift=0.0)

  def run(b, key):  # jitted: one compile instead of one per eager op
    loss, stats = losses.diffusion_loss(fake_unet, b, key, schedule, drop_prob=0.3)
    return loss, stats, seen["drop"], seen["t"]

  loss, stats, drop, t = jax.jit(run)(batch, jax.random.key(0))
  # Epsilon target, zero prediction: the loss is E[eps^2] = 1 over the non-reference views.
  assert abs(float(loss) - 1.0) < 0.01 and abs(float(stats["mse_nonref"]) - 1.0) < 0.01
  assert float(stats["mse_ref"]) > 1e5
  assert abs(float(stats["drop_fraction"]) - 0.3) < 0.03
  assert drop.shape == (2000,) and drop.dtype == jnp.bool_
  t = np.asarray(t)
  assert t.min() > 0 and t.max() <= 1 and abs(t.mean() - 0.5) < 0.03
  with pytest.raises(ValueError, match="lacks"):
    losses.diffusion_loss(fake_unet, {"cond_latents": batch["cond_latents"]}, jax.random.key(0),
                          schedule, drop_prob=0.1)


@pytest.fixture(scope="module")
def unet():
  # One level (no resampling): the smallest UNet with every block kind, to keep
  # the bf16 and gradient compiles short.
  cfg = UNetConfig(channels=(32,), attention_levels=(True,), num_res_blocks=1)
  return host_init(lambda: MultiviewUNet(cfg, rngs=nnx.Rngs(0)), seed=2)


def test_bf16_forward_close_to_f32_and_finite_on_extreme_inputs(unet):
  rng = np.random.default_rng(1)
  batch = _batch(rng, 2, 3)
  f = nnx.jit(lambda m, b, t, dtype: m(b["target_latents"], b["cond_latents"], b["raymaps"],
                                      b["reference_map"], t, drop_reference=jnp.array([True, False]),
                                      compute_dtype=dtype), static_argnames="dtype")
  t = jnp.array([1.0, 1e-4])  # zero-SNR end and nearly clean
  out32, out16 = f(unet, batch, t, jnp.float32), f(unet, batch, t, jnp.bfloat16)
  assert out16.dtype == jnp.float32
  rel = np.linalg.norm(np.asarray(out16 - out32)) / np.linalg.norm(np.asarray(out32))
  assert rel < 0.05, rel
  huge = {k: (v * 1e3 if k != "reference_map" else v) for k, v in batch.items()}
  assert np.all(np.isfinite(np.asarray(f(unet, huge, t, jnp.bfloat16))))
  # ... and so are the gradients through those bf16 activations: d(mean out^2)/d params.
  grads = nnx.jit(nnx.grad(lambda m: jnp.mean(jnp.square(f(m, huge, t, jnp.bfloat16)))))(unet)
  assert_finite_nonzero(grads)


def assert_finite_nonzero(grads):
  """Every gradient leaf finite (no nan_to_num anywhere), and some of them non-zero."""
  leaves = [np.asarray(x, np.float32) for x in jax.tree.leaves(grads)]
  assert leaves and all(np.all(np.isfinite(x)) for x in leaves), "non-finite gradients"
  assert sum(float(np.abs(x).sum()) for x in leaves) > 0, "all gradients zero"


@pytest.mark.slow
def test_bf16_training_gradients_are_finite(unet):
  batch = _batch(np.random.default_rng(2), 2, 3)
  batch["target_latents"] = batch["target_latents"] * 50.0  # far outside unit variance
  schedule = sched.NoiseSchedule()

  @nnx.jit
  def grads(m, batch, rng):
    return nnx.grad(lambda m: losses.diffusion_loss(
        m, batch, rng, schedule, drop_prob=0.5, compute_dtype=jnp.bfloat16)[0])(m)

  assert_finite_nonzero(grads(unet, batch, jax.random.key(3)))


@pytest.mark.slow
def test_remat_gives_the_same_gradients():
  import dataclasses
  cfg = UNetConfig(channels=(32,), attention_levels=(True,), num_res_blocks=1)
  batch = _batch(np.random.default_rng(4), 2, 3)
  schedule = sched.NoiseSchedule()
  grads = []
  for remat in (False, True):
    m = host_init(lambda: MultiviewUNet(dataclasses.replace(cfg, remat=remat), rngs=nnx.Rngs(0)),
                  seed=0)
    g = nnx.jit(lambda m, b, k: nnx.grad(
        lambda m: losses.diffusion_loss(m, b, k, schedule, drop_prob=0.5)[0])(m))(
            m, batch, jax.random.key(1))
    grads.append(jax.tree.leaves(nnx.state(g)))
  for a, b in zip(*grads):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=1e-5)
