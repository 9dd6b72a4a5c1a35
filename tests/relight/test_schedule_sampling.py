"""Noise schedules against analytic formulas; samplers against exact solutions."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from relight import sampling
from relight import schedule as sched
from relight.unet import MultiviewUNet, UNetConfig, host_init


def test_scaled_linear_alphas_cumprod_matches_definition():
  s = sched.NoiseSchedule(zero_terminal_snr=False, prediction="epsilon", logsnr_shift=0.0)
  got = s.alphas_cumprod()
  prod, want = 1.0, []
  for i in range(1000):  # SD: betas linear in sqrt(beta) from 0.00085 to 0.012
    beta = (math.sqrt(0.00085) + i / 999 * (math.sqrt(0.012) - math.sqrt(0.00085))) ** 2
    prod *= 1.0 - beta
    want.append(prod)
  np.testing.assert_allclose(got, want, rtol=1e-12)
  assert s.alpha_bar(0.0) == 1.0
  np.testing.assert_allclose(s.alpha_bar(1.0), want[-1], rtol=1e-12)
  np.testing.assert_allclose(s.alpha_bar(0.5005), 0.5 * (want[499] + want[500]), rtol=1e-12)


def test_zero_terminal_snr_rescale():
  base = sched.NoiseSchedule(zero_terminal_snr=False, prediction="v").alphas_cumprod()
  ztsnr = sched.NoiseSchedule(zero_terminal_snr=True, prediction="v")
  ac = ztsnr.alphas_cumprod()
  assert ac[-1] == 0.0 and ztsnr.alpha_bar(1.0) == 0.0
  np.testing.assert_allclose(ac[0], base[0], rtol=1e-12)
  # sqrt(alpha_bar) is an affine map of the original sqrt(alpha_bar).
  slope, intercept = np.polyfit(np.sqrt(base), np.sqrt(ac), 1)
  np.testing.assert_allclose(np.sqrt(ac), slope * np.sqrt(base) + intercept, atol=1e-12)
  assert np.all(np.diff(ac) < 0)
  with pytest.raises(ValueError, match="prediction='v'"):
    sched.NoiseSchedule(zero_terminal_snr=True, prediction="epsilon")


@pytest.mark.parametrize("n", [1, 4, 64])
def test_logsnr_shift_with_num_views(n):
  base = sched.NoiseSchedule(logsnr_shift=0.0)
  shifted = sched.NoiseSchedule(logsnr_shift="log_n")
  fixed = sched.NoiseSchedule(logsnr_shift=1.5)
  t = np.linspace(0.01, 0.99, 17)
  np.testing.assert_allclose(shifted.logsnr(t, n), base.logsnr(t) - math.log(n), atol=1e-9)
  np.testing.assert_allclose(fixed.logsnr(t, n), base.logsnr(t) - 1.5, atol=1e-9)
  assert shifted.alpha_bar(0.0, n) == 1.0 and shifted.alpha_bar(1.0, n) == 0.0
  # The model's noise-level input: the unshifted time with the same alpha_bar.
  level = shifted.noise_level(t, n)
  np.testing.assert_allclose(base.alpha_bar(level), shifted.alpha_bar(t, n), rtol=1e-9, atol=1e-12)
  if n > 1:
    assert np.all(level > t)  # more views -> noisier at the same t
  np.testing.assert_allclose(shifted.noise_level(np.array([0.0, 1.0]), n), [0.0, 1.0])
  np.testing.assert_allclose(np.asarray(shifted.noise_level(jnp.asarray(t, jnp.float32), n)),
                             level, atol=2e-4)
  a, s = shifted.alpha_sigma(jnp.asarray(t, jnp.float32), n)  # jnp path agrees with numpy
  np.testing.assert_allclose(np.asarray(a) ** 2, shifted.alpha_bar(t, n), atol=1e-5)
  np.testing.assert_allclose(np.asarray(a) ** 2 + np.asarray(s) ** 2, 1.0, atol=1e-6)


def test_prediction_conversions():
  rng = np.random.default_rng(0)
  x0, eps = rng.normal(size=(2, 50))
  alpha = rng.uniform(0.05, 1.0, 50)
  sigma = np.sqrt(1 - alpha ** 2)
  x_t = alpha * x0 + sigma * eps
  v = alpha * eps - sigma * x0  # definition (Salimans & Ho 2022)
  np.testing.assert_allclose(sched.v_from_x0_eps(x0, eps, alpha, sigma), v, atol=1e-12)
  np.testing.assert_allclose(sched.x0_from_v(v, x_t, alpha, sigma), x0, atol=1e-12)
  np.testing.assert_allclose(sched.eps_from_v(v, x_t, alpha, sigma), eps, atol=1e-12)
  np.testing.assert_allclose(sched.x0_from_eps(eps, x_t, alpha, sigma), x0, atol=1e-9)
  np.testing.assert_allclose(sched.eps_from_x0(x0, x_t, alpha, sigma), eps, atol=1e-9)
  s = sched.NoiseSchedule()
  got_x0, got_eps = s.to_x0_eps(s.target(x0, eps, alpha, sigma), x_t, alpha, sigma)
  np.testing.assert_allclose(got_x0, x0, atol=1e-12)
  np.testing.assert_allclose(got_eps, eps, atol=1e-12)


@pytest.mark.parametrize("schedule", [sched.NoiseSchedule(),
                                      sched.NoiseSchedule(prediction="epsilon",
                                                          zero_terminal_snr=False)])
@pytest.mark.parametrize("sampler", sampling.SAMPLERS)
def test_x0_oracle_recovers_x0(schedule, sampler):
  """With the exact x0 (point-mass data) both samplers follow the exact flow."""
  rng = np.random.default_rng(1)
  x0 = jnp.asarray(rng.normal(size=(64,)), jnp.float32)
  x1 = jnp.asarray(rng.normal(size=(64,)), jnp.float32)
  oracle = lambda x, t, a, s: x0
  p = sampling.plan(schedule, 4, sampler, 7)
  np.testing.assert_allclose(np.asarray(sampling.solve(oracle, x1, p)), x0, atol=1e-6)
  end = np.asarray(sampling.solve(oracle, x1, p, final_denoise=False))
  # Exact: x_t = alpha_t x0 + sigma_t e with e = (x_1 - alpha_1 x0) / sigma_1 constant.
  e = (np.asarray(x1) - p.alpha[0] * np.asarray(x0)) / p.sigma[0]
  np.testing.assert_allclose(end, p.alpha[-1] * np.asarray(x0) + p.sigma[-1] * e, atol=1e-5)


@pytest.mark.parametrize("schedule", [sched.NoiseSchedule(),
                                      sched.NoiseSchedule(prediction="epsilon",
                                                          zero_terminal_snr=False,
                                                          logsnr_shift=0.0)])
def test_second_order_sampler_converges_faster_on_gaussian_data(schedule):
  """x0 ~ N(mu, s^2): exact denoiser and exact ODE flow are closed form."""
  mu, s = 0.7, 0.3
  x1 = np.random.default_rng(2).normal(size=(512,))
  denoise = sampling.gaussian_x0_denoiser(mu, s)
  steps = np.array([32, 64, 128])
  errors = {}
  for name in sampling.SAMPLERS:
    errors[name] = []
    for n in steps:
      p = sampling.plan(schedule, 4, name, int(n))
      got = np.asarray(sampling.solve(denoise, jnp.asarray(x1, jnp.float32), p,
                                      final_denoise=False), np.float64)
      exact = sampling.gaussian_flow(x1, p.alpha[0], p.sigma[0], p.alpha[-1], p.sigma[-1],
                                     mu, s)
      errors[name].append(np.sqrt(np.mean((got - exact) ** 2)))
  order = {k: -np.polyfit(np.log(steps), np.log(v), 1)[0] for k, v in errors.items()}
  assert 0.75 < order["ddim"] < 1.25, (order, errors)
  assert order["dpmpp2m"] > 1.5, (order, errors)
  assert np.all(np.array(errors["dpmpp2m"]) < 0.2 * np.array(errors["ddim"])), errors


def test_stiff_end_and_sharp_data_stay_finite():
  """Nearly-deterministic data (s = 1e-4) and a grid ending at t = 1e-6."""
  schedule = sched.NoiseSchedule(prediction="epsilon", zero_terminal_snr=False, logsnr_shift=0.0)
  x1 = jnp.asarray(np.random.default_rng(3).normal(size=(256,)), jnp.float32)
  for sampler in sampling.SAMPLERS:
    p = sampling.plan(schedule, 1, sampler, 20, t_min=1e-6)
    assert np.all(np.isfinite([p.coef_x, p.coef_d, p.coef_prev]))
    out = np.asarray(sampling.solve(sampling.gaussian_x0_denoiser(0.5, 1e-4), x1, p))
    np.testing.assert_allclose(out, 0.5, atol=1e-3)


def test_dynamic_thresholding_matches_imagen_formula():
  rng = np.random.default_rng(4)
  x0 = rng.normal(size=(3, 40)) * np.array([[0.5], [3.0], [10.0]])
  got = np.asarray(sampling.threshold_x0(jnp.asarray(x0, jnp.float32), dynamic_threshold=0.9))
  for row, out in zip(x0, got):
    s = max(np.quantile(np.abs(row), 0.9), 1.0)
    np.testing.assert_allclose(out, np.clip(row, -s, s) / s, atol=1e-5)
  clipped = np.asarray(sampling.threshold_x0(jnp.asarray(x0), clip_x0=2.0))
  np.testing.assert_allclose(clipped, np.clip(x0, -2, 2))


def test_plan_rejects_bad_arguments():
  s = sched.NoiseSchedule()
  with pytest.raises(ValueError, match="sampler"):
    sampling.plan(s, 1, "euler", 10)
  with pytest.raises(ValueError, match="t_min"):
    sampling.plan(s, 1, "ddim", 10, t_min=0.0)


@pytest.fixture(scope="module")
def tiny_unet():
  cfg = UNetConfig(channels=(32, 64), attention_levels=(True, True), num_res_blocks=1)
  return host_init(lambda: MultiviewUNet(cfg, rngs=nnx.Rngs(0)), seed=1)


def test_guided_unet_sampling_is_finite_at_extremes(tiny_unet):
  """Guidance 10, bf16 compute, zero-SNR start, both samplers through one compile."""
  b, n, h, w = 1, 3, 8, 8
  rng = np.random.default_rng(5)
  cond = jnp.asarray(rng.normal(size=(b, n, h, w, 8)) * 3, jnp.float32)
  rays = jnp.asarray(rng.normal(size=(b, n, h, w, 6)), jnp.float32)
  ref = jnp.zeros((b, n, h, w, 1)).at[:, 0].set(1.0)
  schedule = sched.NoiseSchedule()  # v-prediction, zero terminal SNR, log(N) shift
  for sampler in sampling.SAMPLERS:
    out = sampling.sample(tiny_unet, cond, rays, ref, sampler=sampler, steps=4,
                          guidance_scale=10.0, rng=jax.random.key(0), schedule=schedule,
                          compute_dtype=jnp.bfloat16, dynamic_threshold=0.995, clip_x0=4.0)
    assert out.shape == cond.shape and np.all(np.isfinite(np.asarray(out)))
    assert np.abs(np.asarray(out)).max() <= 4.0 + 1e-5


def test_guided_sampling_gradients_are_finite_at_extremes():
  """The same extremes (guidance 10, bf16, zero-SNR start, x0 guards), now the gradient of
  a scalar of the sample w.r.t. the UNet's parameters, through the solver: finite. A
  one-level UNet (every block kind) keeps the backward compile short."""
  unet = host_init(lambda: MultiviewUNet(UNetConfig(channels=(32,), attention_levels=(True,)),
                                         rngs=nnx.Rngs(0)), seed=3)
  b, n, h, w = 1, 3, 8, 8
  rng = np.random.default_rng(6)
  cond = jnp.asarray(rng.normal(size=(b, n, h, w, 8)) * 3, jnp.float32)
  rays = jnp.asarray(rng.normal(size=(b, n, h, w, 6)), jnp.float32)
  ref = jnp.zeros((b, n, h, w, 1)).at[:, 0].set(1.0)
  schedule = sched.NoiseSchedule()
  assert sampling.plan(schedule, n, "ddim", 2).alpha[0] == 0.0  # the solver starts at zero SNR

  def loss(m):
    out = sampling.sample(m, cond, rays, ref, sampler="ddim", steps=2, guidance_scale=10.0,
                          rng=jax.random.key(1), schedule=schedule, compute_dtype=jnp.bfloat16,
                          dynamic_threshold=0.995, clip_x0=4.0)
    return jnp.mean(jnp.square(out))

  grads = nnx.jit(nnx.grad(loss))(unet)
  leaves = [np.asarray(x, np.float32) for x in jax.tree.leaves(grads)]
  assert leaves and all(np.all(np.isfinite(x)) for x in leaves), "non-finite gradients"
  assert sum(float(np.abs(x).sum()) for x in leaves) > 0, "all gradients zero"
