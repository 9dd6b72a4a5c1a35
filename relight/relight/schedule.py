"""Noise schedules in continuous time t in [0, 1], targets and conversions.

Forward process: x_t = alpha(t) x0 + sigma(t) eps with alpha^2 + sigma^2 = 1
(variance preserving), alpha_bar = alpha^2. t = 0 is clean data, t = 1 the
noisiest level. The base schedule is the discrete one of Stable Diffusion
(1000 steps, "scaled_linear" betas) or "cosine"; continuous t interpolates
alpha_bar linearly between the grid points t_i = (i + 1) / T with
alpha_bar(0) = 1.

Options:
* zero_terminal_snr: rescale sqrt(alpha_bar) (Lin et al. 2024, "Common
  diffusion noise schedules and sample steps are flawed") so that
  alpha_bar(1) == 0 exactly while alpha_bar at the first step is unchanged.
  Needs prediction="v" (at alpha = 0 an epsilon prediction says nothing
  about x0).
* log-SNR shift with the number of views N (CAT3D): logsnr'(t) = logsnr(t) -
  shift, shift = log(N) * logsnr_shift_scale ("log_n") or a fixed number; more
  views -> more noise at the same t. In closed form
  alpha_bar' = alpha_bar / (alpha_bar + (1 - alpha_bar) e^shift), exact at both
  ends (0 -> 0, 1 -> 1).
"""
import dataclasses

import gin
import jax.numpy as jnp
import numpy as np


def scaled_linear_alphas_cumprod(num_steps=1000, beta_start=0.00085, beta_end=0.012):
  """Stable Diffusion's schedule: betas linear in sqrt space. float64 [T]."""
  betas = np.linspace(beta_start ** 0.5, beta_end ** 0.5, num_steps, dtype=np.float64) ** 2
  return np.cumprod(1.0 - betas)


def cosine_alphas_cumprod(num_steps=1000, s=0.008, max_beta=0.999):
  """Nichol & Dhariwal's cosine schedule at t_i = (i + 1) / T. float64 [T]."""
  f = lambda t: np.cos((t + s) / (1 + s) * np.pi / 2) ** 2
  t = np.arange(num_steps + 1, dtype=np.float64) / num_steps
  betas = np.minimum(1 - f(t[1:]) / f(t[:-1]), max_beta)
  return np.cumprod(1.0 - betas)


def rescale_zero_terminal_snr(alphas_cumprod):
  """Shift and scale sqrt(alpha_bar) so the last entry is 0, the first kept."""
  a = np.sqrt(alphas_cumprod)
  a0, a_last = a[0], a[-1]
  a = (a - a_last) * a0 / (a0 - a_last)
  out = a ** 2
  out[-1] = 0.0  # exact, not 1e-17
  return out


@gin.configurable
@dataclasses.dataclass(frozen=True)
class NoiseSchedule:
  """Continuous-time VP schedule; see the module docstring."""
  kind: str = "scaled_linear"          # "scaled_linear" | "cosine"
  num_train_steps: int = 1000
  prediction: str = "v"                # "epsilon" | "v"
  zero_terminal_snr: bool = True
  logsnr_shift: str | float = "log_n"  # "log_n" | a fixed shift | 0.0 for none
  logsnr_shift_scale: float = 1.0      # multiplies log(N) in "log_n" mode

  def __post_init__(self):
    if self.kind not in ("scaled_linear", "cosine"):
      raise ValueError(f"NoiseSchedule: unknown kind {self.kind!r}")
    if self.prediction not in ("epsilon", "v"):
      raise ValueError(f"NoiseSchedule: prediction must be 'epsilon' or 'v', got {self.prediction!r}")
    if self.zero_terminal_snr and self.prediction == "epsilon":
      raise ValueError("NoiseSchedule: zero_terminal_snr needs prediction='v' "
                       "(x0 is not recoverable from epsilon at alpha = 0)")
    if not (self.logsnr_shift == "log_n" or isinstance(self.logsnr_shift, (int, float))):
      raise ValueError(f"NoiseSchedule: logsnr_shift must be 'log_n' or a number, "
                       f"got {self.logsnr_shift!r}")

  def alphas_cumprod(self):
    """The discrete base schedule, float64 [T] (before any shift)."""
    if self.kind == "scaled_linear":
      ac = scaled_linear_alphas_cumprod(self.num_train_steps)
    else:
      ac = cosine_alphas_cumprod(self.num_train_steps)
    return rescale_zero_terminal_snr(ac) if self.zero_terminal_snr else ac

  def shift(self, num_views):
    """The log-SNR shift for N views (subtracted from log-SNR)."""
    if self.logsnr_shift == "log_n":
      return self.logsnr_shift_scale * float(np.log(num_views))
    return float(self.logsnr_shift)

  def alpha_bar(self, t, num_views=1):
    """alpha_bar at continuous t (any shape, jnp or np), shifted for N views."""
    grid = np.concatenate([[1.0], self.alphas_cumprod()])
    tt = np.linspace(0.0, 1.0, self.num_train_steps + 1)
    xp = jnp if not isinstance(t, (np.ndarray, float, int)) else np
    ab = xp.interp(t, tt, grid.astype(np.float32) if xp is jnp else grid)
    e = np.exp(self.shift(num_views))
    if e == 1.0:
      return ab
    return ab / (ab + (1.0 - ab) * e)

  def noise_level(self, t, num_views=1):
    """What the denoiser is conditioned on: the time of the *unshifted* schedule
    with the same alpha_bar as the shifted one at t (= t without a shift).

    In [0, 1] and finite at both ends (log-SNR is not), and it means the same
    noise level for every N, so one model serves all curriculum stages.
    """
    if self.shift(num_views) == 0.0:
      return t
    ab = self.alpha_bar(t, num_views)
    grid = np.concatenate([[1.0], self.alphas_cumprod()])[::-1]  # increasing
    tt = np.linspace(0.0, 1.0, self.num_train_steps + 1)[::-1]
    if isinstance(ab, np.ndarray) or np.isscalar(ab):
      return np.interp(ab, grid, tt)
    return jnp.interp(ab, jnp.asarray(grid, jnp.float32), jnp.asarray(tt, jnp.float32))

  def alpha_sigma(self, t, num_views=1):
    """(alpha, sigma) at t; alpha^2 + sigma^2 = 1."""
    ab = self.alpha_bar(t, num_views)
    xp = np if isinstance(ab, np.ndarray) else jnp
    return xp.sqrt(ab), xp.sqrt(xp.clip(1.0 - ab, 0.0, 1.0))

  def logsnr(self, t, num_views=1):
    """log(alpha^2 / sigma^2); +inf at t = 0, -inf at a zero-SNR end."""
    ab = np.asarray(self.alpha_bar(np.asarray(t, np.float64), num_views))
    with np.errstate(divide="ignore"):
      return np.log(ab) - np.log1p(-ab)

  # Conversions between the model output and (x0, eps); alpha, sigma
  # broadcast against x. The v forms are safe everywhere.
  def target(self, x0, eps, alpha, sigma):
    """Training target of the configured prediction type."""
    return eps if self.prediction == "epsilon" else v_from_x0_eps(x0, eps, alpha, sigma)

  def to_x0_eps(self, output, x_t, alpha, sigma):
    """Model output -> (x0, eps) predictions."""
    if self.prediction == "v":
      return x0_from_v(output, x_t, alpha, sigma), eps_from_v(output, x_t, alpha, sigma)
    return x0_from_eps(output, x_t, alpha, sigma), output


def v_from_x0_eps(x0, eps, alpha, sigma):
  return alpha * eps - sigma * x0


def x0_from_v(v, x_t, alpha, sigma):
  return alpha * x_t - sigma * v


def eps_from_v(v, x_t, alpha, sigma):
  return sigma * x_t + alpha * v


def x0_from_eps(eps, x_t, alpha, sigma, min_alpha=1e-4):
  """(x_t - sigma eps) / alpha with alpha floored (only epsilon-prediction needs it)."""
  return (x_t - sigma * eps) / jnp.maximum(alpha, min_alpha)


def eps_from_x0(x0, x_t, alpha, sigma, min_sigma=1e-6):
  return (x_t - alpha * x0) / jnp.maximum(sigma, min_sigma)
