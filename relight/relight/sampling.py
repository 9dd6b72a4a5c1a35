"""Samplers for the probability-flow ODE: DDIM and DPM-Solver++(2M).

Both are written in data-prediction (x0) form on a decreasing time grid
t_0 = t_max > t_1 > ... > t_S = t_min > 0, with per-step coefficients
computed on the host in float64 from (alpha, sigma) alone, never from log-SNR
itself, so both ends are exact and finite:

  x_{i+1} = (sigma_{i+1} / sigma_i) x_i + (alpha_{i+1} - alpha_i sigma_{i+1} / sigma_i) D_i

DDIM (eta = 0): D_i = x0_i. DPM-Solver++(2M) (Lu et al. 2022):
D_i = x0_i + (x0_i - x0_{i-1}) / (2 r_i), r_i = h_{i-1} / h_i, h = step in
log-SNR/2 (lambda = log(alpha / sigma)). Where a step length in lambda is
infinite (the first step from a zero-SNR start, the step after it) the
solver drops to first order there.

Default grid: uniform in log-SNR (see `time_grid`). The model is never evaluated at t = 0 (sigma = 0, where epsilon is
undefined and the ODE is stiffest): the grid ends at t_min (default: the
first training step, 1 / T) and a final evaluation there returns the x0
prediction ("denoise to zero"). NFE = steps + 1 (x2 batch with guidance).

Classifier-free guidance (`sample`): the conditional and the
reference-masked (drop_reference=True) predictions are made in one batch of
2B and combined as out = out_uncond + w (out_cond - out_uncond); w = 1 is
the conditional model alone (then only B are evaluated). Because x0, eps and
v are all affine in the model output at fixed x_t, guiding on the model
output equals guiding on x0.

x0 clipping: `clip_x0=c` clips x0 predictions to [-c, c];
`dynamic_threshold=p` (Imagen) uses per-sample s = max(quantile_p(|x0|), c)
(c defaults to 1), x0 <- clip(x0, -s, s) * c / s.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from relight import schedule as sched

SAMPLERS = ("ddim", "dpmpp2m")


@dataclasses.dataclass(frozen=True)
class SolverPlan:
  """Host-side (float64) time grid and per-step coefficients, length S = steps."""
  times: np.ndarray      # [S + 1] from t_max down to t_min
  model_times: np.ndarray  # [S + 1] schedule.noise_level(times, N): the UNet's input
  alpha: np.ndarray      # [S + 1]
  sigma: np.ndarray      # [S + 1]
  coef_x: np.ndarray     # [S] sigma_{i+1} / sigma_i
  coef_d: np.ndarray     # [S] alpha_{i+1} - alpha_i * coef_x
  coef_prev: np.ndarray  # [S] 1 / (2 r_i) for 2M, 0 where first order

  @property
  def steps(self):
    return len(self.coef_x)


def time_grid(schedule, num_views, steps, t_max, t_min, spacing):
  """Decreasing times [steps + 1] from t_max to t_min.

  "logsnr": uniform in log-SNR (the solvers' natural variable; uniform t puts
  one huge log-SNR step at the end, where log-SNR diverges like -log t, and
  spoils the convergence order). With a zero-SNR start (log-SNR = -inf at
  t_max) the first node is t_max and the other `steps` nodes are uniform in
  log-SNR from one uniform-in-t step below t_max down to t_min.
  "time": uniform in t.
  """
  if spacing == "time":
    return np.linspace(t_max, t_min, steps + 1, dtype=np.float64)
  if spacing != "logsnr":
    raise ValueError(f"spacing must be 'logsnr' or 'time', got {spacing!r}")
  fine_t = np.linspace(t_min, t_max, 20001, dtype=np.float64)
  fine_l = schedule.logsnr(fine_t, num_views)  # decreasing in t
  finite = np.isfinite(fine_l)
  to_t = lambda lam: np.interp(lam, fine_l[finite][::-1], fine_t[finite][::-1])
  if np.isfinite(fine_l[-1]):
    times = to_t(np.linspace(fine_l[-1], fine_l[0], steps + 1))
  else:
    t_first = t_max - (t_max - t_min) / steps
    lam_first = schedule.logsnr(np.array([t_first]), num_views)[0]
    times = np.concatenate([[t_max], to_t(np.linspace(lam_first, fine_l[0], steps))])
  times[0], times[-1] = t_max, t_min
  return times


def plan(schedule, num_views, sampler, steps, *, t_max=1.0, t_min=None, spacing="logsnr"):
  """Builds the SolverPlan for `sampler` with `steps` steps (see `time_grid`)."""
  if sampler not in SAMPLERS:
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
  if steps < 1:
    raise ValueError(f"steps must be >= 1, got {steps}")
  t_min = 1.0 / schedule.num_train_steps if t_min is None else t_min
  if not 0.0 < t_min < t_max <= 1.0:
    raise ValueError(f"need 0 < t_min < t_max <= 1, got t_min={t_min}, t_max={t_max}")
  times = time_grid(schedule, num_views, steps, t_max, t_min, spacing)
  alpha, sigma = schedule.alpha_sigma(times, num_views)
  alpha, sigma = np.asarray(alpha, np.float64), np.asarray(sigma, np.float64)
  coef_x = sigma[1:] / sigma[:-1]  # sigma > 0 on the whole grid (t_min > 0)
  coef_d = alpha[1:] - alpha[:-1] * coef_x
  with np.errstate(divide="ignore"):
    lam = np.log(alpha) - np.log(sigma)  # -inf at a zero-SNR start
  h = lam[1:] - lam[:-1]
  coef_prev = np.zeros(steps)
  if sampler == "dpmpp2m":
    for i in range(1, steps):
      if np.isfinite(h[i]) and np.isfinite(h[i - 1]) and h[i] > 0 and h[i - 1] > 0:
        coef_prev[i] = 0.5 * h[i] / h[i - 1]  # 1 / (2 r_i)
  model_times = np.asarray(schedule.noise_level(times, num_views), np.float64)
  return SolverPlan(times, model_times, alpha, sigma, coef_x, coef_d, coef_prev)


def threshold_x0(x0, clip_x0=None, dynamic_threshold=None):
  """Static clipping and/or Imagen dynamic thresholding over all but axis 0."""
  if dynamic_threshold is not None:
    c = 1.0 if clip_x0 is None else clip_x0
    flat = jnp.abs(x0.reshape(x0.shape[0], -1)).astype(jnp.float32)
    s = jnp.maximum(jnp.quantile(flat, dynamic_threshold, axis=1), c)
    s = s.reshape((-1,) + (1,) * (x0.ndim - 1))
    return jnp.clip(x0, -s, s) * (c / s)
  if clip_x0 is not None:
    return jnp.clip(x0, -clip_x0, clip_x0)
  return x0


def plan_arrays(solver_plan, final_denoise=True):
  """Per-evaluation rows (model t, alpha, sigma, coef_x, coef_d, coef_prev), f32 arrays.

  With final_denoise one more row evaluates the model at t_min and returns
  its x0 (coef_x = 0, coef_d = 1), so the model appears once in the scan.
  """
  p = solver_plan
  rows = [p.model_times[:-1], p.alpha[:-1], p.sigma[:-1], p.coef_x, p.coef_d, p.coef_prev]
  if final_denoise:
    last = [p.model_times[-1], p.alpha[-1], p.sigma[-1], 0.0, 1.0, 0.0]
    rows = [np.append(r, v) for r, v in zip(rows, last)]
  return tuple(jnp.asarray(r, jnp.float32) for r in rows)


def solver_update(x, x0, x0_prev, row):
  """One step x_i -> x_{i+1} given the x0 predictions at t_i and t_{i-1}."""
  _, _, _, cx, cd, cp = row
  return cx * x + cd * (x0 + cp * (x0 - x0_prev))


def solve(denoise_x0, x_init, solver_plan, *, final_denoise=True, clip_x0=None,
          dynamic_threshold=None):
  """Integrates the ODE from x_init at t_max; traceable (one lax.scan).

  Args:
    denoise_x0: (x, t, alpha, sigma) -> x0 prediction (scalars; t is the
      model's noise-level input, `NoiseSchedule.noise_level`).
    x_init: state at t_max.
    solver_plan: SolverPlan, or the tuple of `plan_arrays` (then final_denoise
      is whatever the arrays were built with).
    final_denoise: return the x0 prediction at t_min (else the ODE state there).
  """
  rows = (solver_plan if isinstance(solver_plan, tuple)
          else plan_arrays(solver_plan, final_denoise))
  guard = lambda x0: threshold_x0(x0, clip_x0, dynamic_threshold)

  def step(carry, row):
    x, x0_prev = carry
    x0 = guard(denoise_x0(x, *row[:3]))
    return (solver_update(x, x0, x0_prev, row), x0), None

  (x, _), _ = jax.lax.scan(step, (x_init, jnp.zeros_like(x_init)), rows)
  return x


def sample(unet, cond_latents, raymaps, reference_map, *, sampler="ddim", steps=50,
           guidance_scale=3.0, rng, schedule, clip_x0=None, dynamic_threshold=None,
           t_min=None, spacing="logsnr", compute_dtype=jnp.float32):
  """Relit latents [B, N, h, w, C] for all views (scaled latent space).

  Args:
    unet: MultiviewUNet.
    cond_latents [B, N, h, w, C * (1 + context_sets)], raymaps [B, N, h, w, 6], reference_map [B, N, h, w, 1].
    sampler: "ddim" | "dpmpp2m"; steps: solver steps (NFE = steps + 1).
    guidance_scale: CFG weight w (1 = no guidance; the paper's default 3).
    rng: key of the initial noise.
    schedule: NoiseSchedule (shifted with N = cond_latents.shape[1]).
    clip_x0, dynamic_threshold: x0 guards (module docstring).
    compute_dtype: UNet compute dtype (the solver state stays float32).
  Both samplers with the same `steps` share one compiled program.
  """
  solver_plan = plan(schedule, cond_latents.shape[1], sampler, steps, t_min=t_min,
                     spacing=spacing)
  # The sample has one set of latents (cond_latents may carry context sets after it).
  x_init = jax.random.normal(rng, cond_latents.shape[:-1] + (unet.config.latent_channels,), jnp.float32)
  return _sample_jit(unet, cond_latents, raymaps, reference_map, x_init,
                     jnp.float32(guidance_scale), plan_arrays(solver_plan),
                     prediction=schedule.prediction, use_cfg=guidance_scale != 1.0,
                     clip_x0=clip_x0, dynamic_threshold=dynamic_threshold,
                     compute_dtype=compute_dtype)


def make_guided_denoiser(unet, cond_latents, raymaps, reference_map, guidance_scale, prediction,
                         *, use_cfg=True, compute_dtype=jnp.float32):
  """(x, t, alpha, sigma) -> guided x0 prediction of the multiview UNet."""
  b = cond_latents.shape[0]
  twice = lambda a: jnp.concatenate([a, a], axis=0)

  def denoise_x0(x, t, alpha, sigma):
    if use_cfg:
      drop = jnp.arange(2 * b) >= b  # first half conditional, second reference-masked
      out = unet(twice(x), twice(cond_latents), twice(raymaps), twice(reference_map),
                 jnp.full((2 * b,), t), drop_reference=drop, compute_dtype=compute_dtype)
      cond, uncond = out[:b], out[b:]
      out = uncond + guidance_scale * (cond - uncond)
    else:
      out = unet(x, cond_latents, raymaps, reference_map, jnp.full((b,), t),
                 compute_dtype=compute_dtype)
    out = out.astype(jnp.float32)
    if prediction == "v":
      return sched.x0_from_v(out, x, alpha, sigma)
    return sched.x0_from_eps(out, x, alpha, sigma)

  return denoise_x0


@nnx.jit(static_argnames=("prediction", "use_cfg", "clip_x0", "dynamic_threshold",
                          "compute_dtype"))
def _sample_jit(unet, cond_latents, raymaps, reference_map, x_init, guidance_scale, rows, *,
                prediction, use_cfg, clip_x0, dynamic_threshold, compute_dtype):
  denoise = make_guided_denoiser(unet, cond_latents, raymaps, reference_map, guidance_scale,
                                 prediction, use_cfg=use_cfg, compute_dtype=compute_dtype)
  return solve(denoise, x_init, rows, clip_x0=clip_x0, dynamic_threshold=dynamic_threshold)


# ----------------------------------------------------------------------------
# Gaussian data: exact denoiser and exact ODE flow (tests and the bench).


def gaussian_x0_denoiser(mu, s):
  """E[x0 | x_t] for x0 ~ N(mu, s^2) elementwise: the exact denoiser."""

  def denoise_x0(x, t, alpha, sigma):
    var = alpha ** 2 * s ** 2 + sigma ** 2
    return mu + alpha * s ** 2 / var * (x - alpha * mu)

  return denoise_x0


def gaussian_flow(x_start, alpha_start, sigma_start, alpha_end, sigma_end, mu, s):
  """Exact probability-flow ODE map for x0 ~ N(mu, s^2): x(t_start) -> x(t_end)."""
  std = lambda a, sg: np.sqrt(a ** 2 * s ** 2 + sg ** 2)
  return alpha_end * mu + std(alpha_end, sigma_end) / std(alpha_start, sigma_start) * (
      x_start - alpha_start * mu)
