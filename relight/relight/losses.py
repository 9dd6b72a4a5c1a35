"""Training losses: the multiview diffusion loss and the VAE loss.

Both return (scalar loss, dict of named scalar stats) and are pure functions
of (module, batch, rng), ready for `nnx.value_and_grad(..., has_aux=True)`.
"""
import jax
import jax.numpy as jnp

from relight import conditioning
from relight import raymap as raymap_lib
from relight import vae as vae_lib

BATCH_KEYS = ("target_latents", "cond_latents", "raymaps", "reference_map")


def diffusion_loss(unet, batch, rng, schedule, *, drop_prob, reference_weight=0.0,
                   compute_dtype=jnp.float32, residual=False, max_noise_fraction=0.0,
                   pixel_loss=None):
  """MSE on the schedule's target (epsilon or v) over all views (+ an optional pixel term).

  Args:
    unet: MultiviewUNet.
    batch: dict with
      target_latents [B, N, h, w, C]: scaled clean latents of the relit targets,
      cond_latents [B, N, h, w, C * K]: scaled latents of the input images (K sets: the
        first is what residual latents are relative to, the rest context, UNetConfig.context_sets),
      raymaps [B, N, h, w, 6], reference_map [B, N, h, w, 1].
    rng: PRNG key (noise, times, reference dropping).
    schedule: schedule.NoiseSchedule (its log-SNR shift uses N from the batch).
    drop_prob: probability per scene of masking the reference (CFG training).
    reference_weight: loss weight of the reference view (its target is its own
      input, so 0 by default: the views to relight carry the loss).
    residual: diffuse target - cond (what relighting changes) instead of the target;
      the sampler's result is then added to the conditioning latents
      (relight.conditioning.relit_images). A model that has learned nothing returns its
      input instead of the data set's mean image.
    max_noise_fraction: probability per scene of t = 1 exactly (pure noise under the
      zero-terminal-SNR schedule), where a few-step sampler makes its first and most
      consequential prediction; the rest of the scenes draw t uniformly.
    pixel_loss: optional {"vae", "latent_scale", "inputs", "targets", "weight",
      "pixel_residual"}: adds weight * MSE, over the non-reference views, between the
      images the x0 prediction decodes to (relight.conditioning.compose, as the
      sampler's result is composed) and the target images [B, N, H, W, 3] in [-1, 1];
      the trainer differentiates the UNet's parameters only, so the decoder stays fixed.
  Returns:
    loss, stats {"loss", "mse_nonref", "mse_ref", "drop_fraction"} (+ "pixel_mse").
  """
  missing = [k for k in BATCH_KEYS if k not in batch]
  if missing:
    raise ValueError(f"diffusion_loss: batch lacks {missing}")
  x0 = batch["target_latents"].astype(jnp.float32)
  base = batch["cond_latents"][..., :x0.shape[-1]].astype(jnp.float32)  # context sets follow it
  if residual:
    x0 = x0 - base
  b, n = x0.shape[:2]
  k_t, k_eps, k_drop = jax.random.split(rng, 3)
  t = 1.0 - jax.random.uniform(k_t, (b,))  # (0, 1]: never the noise-free end
  if max_noise_fraction:  # its own key, so runs without it draw what they always drew
    at_max = jax.random.bernoulli(jax.random.fold_in(k_t, 1), max_noise_fraction, (b,))
    t = jnp.where(at_max, 1.0, t)
  eps = jax.random.normal(k_eps, x0.shape)
  drop = jax.random.bernoulli(k_drop, drop_prob, (b,))
  alpha, sigma = schedule.alpha_sigma(t, num_views=n)
  alpha, sigma = alpha[:, None, None, None, None], sigma[:, None, None, None, None]
  x_t = alpha * x0 + sigma * eps
  pred = unet(x_t, batch["cond_latents"], batch["raymaps"], batch["reference_map"],
              schedule.noise_level(t, n), drop_reference=drop, compute_dtype=compute_dtype)
  target = schedule.target(x0, eps, alpha, sigma)
  per_view = jnp.mean(jnp.square(pred - target), axis=(2, 3, 4))  # [B, N]
  is_ref = raymap_lib.reference_views(batch["reference_map"])
  weights = jnp.where(is_ref, reference_weight, 1.0)
  loss = jnp.sum(per_view * weights) / jnp.maximum(jnp.sum(weights), 1e-8)
  mean_over = lambda values, m: jnp.sum(values * m) / jnp.maximum(jnp.sum(m), 1.0)  # over views in m
  stats = {"mse_nonref": mean_over(per_view, ~is_ref), "mse_ref": mean_over(per_view, is_ref),
           "drop_fraction": jnp.mean(drop.astype(jnp.float32))}
  if pixel_loss is not None:
    x0_pred, _ = schedule.to_x0_eps(pred.astype(jnp.float32), x_t, alpha, sigma)
    vae = pixel_loss["vae"]
    images = conditioning.compose(vae, x0_pred, base, pixel_loss["inputs"][..., :3], pixel_loss["latent_scale"], residual=residual,
                                  pixel_residual=pixel_loss.get("pixel_residual", False))
    targets = pixel_loss["targets"].astype(jnp.float32)
    pixel_view = jnp.mean(jnp.square(images - targets), axis=(2, 3, 4))  # [B, N]
    pixel_mse = mean_over(pixel_view, ~is_ref)
    loss = loss + pixel_loss["weight"] * pixel_mse
    stats["pixel_mse"] = pixel_mse
  stats["loss"] = loss
  return loss, stats


def vae_loss(vae, images, rng, *, kl_weight, lpips_fn=None, lpips_weight=1.0):
  """L1 reconstruction + kl_weight * KL (+ lpips_weight * LPIPS if given).

  Args:
    vae: KLAutoencoder.
    images: [B, H, W, 3] in [-1, 1].
    kl_weight: weight of the KL per latent element (SD uses ~1e-6 per pixel sum).
    lpips_fn: optional (x, y) -> [B] perceptual distance on [-1, 1] images.
  Returns:
    loss, stats {"loss", "l1", "kl", "lpips"?}.
  """
  recon, mean, logvar = vae(images, rng)
  l1 = jnp.mean(jnp.abs(recon - images))
  kl = jnp.mean(vae_lib.kl_to_standard_normal(mean, logvar)) / mean[0].size
  loss = l1 + kl_weight * kl
  stats = {"l1": l1, "kl": kl}
  if lpips_fn is not None:
    perceptual = jnp.mean(lpips_fn(recon, images))
    loss = loss + lpips_weight * perceptual
    stats["lpips"] = perceptual
  stats["loss"] = loss
  return loss, stats


def decoder_loss(vae, images):
  """MSE of decode(encoder mean) against images [B, H, W, 3] in [-1, 1]: the decoder
  fine-tuning loss (the denoiser produces latents like the encoder's means)."""
  mean, _ = vae.encode(images)
  mse = jnp.mean(jnp.square(vae.decode(mean) - images))
  return mse, {"mse": mse}
