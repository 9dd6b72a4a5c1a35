"""The denoiser's conditioning of groups of views: one builder for the trainer, its
held-out scoring and the relight CLI.

A group is N views of one scene with the reference at index 0. Its conditioning is
the VAE posterior means of the input images (times the latent scale), raymaps
relative to the reference camera at latent resolution, and the one-channel
reference map (ones on view 0).
"""
import jax
import jax.numpy as jnp
from flax import nnx

from relight import raymap as raymap_lib
from relight import sampling


def encode_latents(vae, images, latent_scale):
  """images [B, N, H, W, 3] in [-1, 1] -> scaled posterior means [B, N, h, w, C] (no gradient)."""
  b, n = images.shape[:2]
  mean, _ = vae.encode(images.reshape((-1,) + images.shape[2:]))
  return jax.lax.stop_gradient(mean * latent_scale).reshape((b, n) + mean.shape[1:])


def build(vae, inputs, camera_to_world, intrinsics, latent_scale):
  """Conditioning of B groups, the reference first in each.

  Args:
    vae: KLAutoencoder.
    inputs: [B, N, H, W, 3 K] input images in [-1, 1]: K images per view (the first is the one
      relighting starts from; the others context, UNetConfig.context_sets = K - 1), each
      encoded alone and their latents concatenated.
    camera_to_world: [B, N, 4, 4]; intrinsics: [B, N, 3, 3] in pixels of H x W.
    latent_scale: scalar (1 / std of the VAE latents).
  Returns:
    {"cond_latents" [B, N, h, w, C K], "raymaps" [B, N, h, w, 6],
     "reference_map" [B, N, h, w, 1]}, all in the latents' dtype.
  """
  if inputs.shape[-1] % 3:
    raise ValueError(f"conditioning.build: inputs of {inputs.shape[-1]} channels are not RGB images")
  cond = jnp.concatenate([encode_latents(vae, inputs[..., k:k + 3], latent_scale)
                          for k in range(0, inputs.shape[-1], 3)], axis=-1)
  n, latent_hw, image_hw = cond.shape[1], cond.shape[2:4], inputs.shape[2:4]
  rays = jax.vmap(lambda c2w, k: raymap_lib.raymaps(c2w, k, latent_hw, image_hw, 0))(
      camera_to_world, intrinsics)
  ref = jnp.broadcast_to(raymap_lib.reference_map(n, latent_hw, 0), cond.shape[:4] + (1,))
  return {"cond_latents": cond, "raymaps": rays.astype(cond.dtype),
          "reference_map": ref.astype(cond.dtype)}


def relit_images(unet, vae, latent_scale, inputs, camera_to_world, intrinsics, *, steps, guidance,
                 sampler, rng, schedule, residual=False, pixel_residual=False):
  """Relights B groups: inputs [B, N, H, W, 3 K] in [-1, 1] (view 0 the reference; K images a
  view, see `build`) ->
  [B, N, H, W, 3] in [-1, 1], every view lit like view 0 (the reference's own output
  is the model's too; callers keep the reference's pixels).

  residual: the model diffuses relit - cond latents (losses.diffusion_loss's residual):
  the sample is added to the conditioning latents before decoding.
  pixel_residual (with residual): the relit images are the inputs plus what the sample
  changes in pixels, inputs + decode(cond + z) - decode(cond) (`compose`).
  """
  cond = _build_jit(vae, jnp.asarray(inputs), jnp.asarray(camera_to_world, jnp.float32),
                    jnp.asarray(intrinsics, jnp.float32), jnp.float32(latent_scale))
  z = sampling.sample(unet, cond["cond_latents"], cond["raymaps"], cond["reference_map"],
                      sampler=sampler, steps=steps, guidance_scale=guidance, rng=rng,
                      schedule=schedule)
  return _compose_jit(vae, z, cond["cond_latents"][..., :z.shape[-1]], jnp.asarray(inputs, jnp.float32)[..., :3],
                      jnp.float32(latent_scale), residual=bool(residual), pixel_residual=bool(pixel_residual))


def decode(vae, z, latent_scale):
  """Scaled latents [B, N, h, w, C] -> images [B, N, H, W, 3] (unclipped)."""
  b, n = z.shape[:2]
  x = vae.decode(z.reshape((-1,) + z.shape[2:]) / latent_scale)
  return x.reshape((b, n) + x.shape[1:])


def compose(vae, z, cond_latents, inputs, latent_scale, *, residual, pixel_residual):
  """The relit images [B, N, H, W, 3] in [-1, 1] of a sample z (or an x0 prediction).

  residual: z is relit - cond latents. pixel_residual: the inputs plus the change the
  sample makes in pixels, inputs + decode(cond + z) - decode(cond): the VAE's round-trip
  error on what relighting leaves alone (texture, edges; about 24 dB on matte objects at
  the previous model's 16x16x8 latents) cancels, and a sample of zeros returns the inputs exactly.
  """
  if not residual:
    return jnp.clip(decode(vae, z, latent_scale), -1.0, 1.0)
  relit = decode(vae, z + cond_latents, latent_scale)
  if pixel_residual:
    relit = inputs.astype(relit.dtype) + relit - jax.lax.stop_gradient(decode(vae, cond_latents, latent_scale))
  return jnp.clip(relit, -1.0, 1.0)


_build_jit = nnx.jit(build)
_compose_jit = nnx.jit(compose, static_argnames=("residual", "pixel_residual"))


def gaussian_blur_matrix(size, sigma, truncate=4.0):
  """[size, size] 1-D Gaussian blur with zero padding: out = M @ x along one axis.

  The kernel is scipy.ndimage's: radius int(truncate * sigma + 0.5), normalised over the
  whole radius (pixels past the border count as zeros).
  """
  radius = int(truncate * float(sigma) + 0.5)
  offsets = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
  kernel = jnp.exp(-0.5 * (offsets / sigma)**2)
  kernel = kernel / jnp.sum(kernel)
  dist = jnp.arange(size)[None, :] - jnp.arange(size)[:, None]  # column - row
  return jnp.where(jnp.abs(dist) <= radius, kernel[jnp.clip(dist + radius, 0, 2 * radius)], 0.0)


def masked_blur(images, masks, sigma):
  """Gaussian blur of `sigma` pixels of images [..., H, W, C] over the masks [..., H, W] (coverage
  in [0, 1]) only, normalised by the mask's own blur, so the background neither leaks in nor dims
  the border. -> [..., H, W, C] float32."""
  images = jnp.asarray(images, jnp.float32)
  w = jnp.clip(jnp.asarray(masks, jnp.float32), 0.0, 1.0)[..., None]
  rows = gaussian_blur_matrix(images.shape[-3], sigma)
  cols = gaussian_blur_matrix(images.shape[-2], sigma)
  blur = lambda x: jnp.einsum("ij,...jkc,lk->...ilc", rows, x, cols)
  # Where the blurred mask is ~0 the coverage w is 0 too (w <= its own blur's support).
  return blur(w * images) / jnp.maximum(blur(w), 1e-6)


def low_passed_change(relit, conditioning, masks, sigma):
  """The relit images with the change the model made to its conditioning images low-passed
  inside the object: cond + blur_mask(relit - cond), a Gaussian of `sigma` pixels normalised
  by the mask's own blur, so the background neither leaks in nor dims the border.

  Why: relighting changes shading, which varies slowly over the image (a gain fitted per 8 x 8
  block of relit_gt beats any global recolouring, docs/relight_train.md), while the VAE
  decoder's differences between decode(cond + z) and decode(cond) carry pixel-scale speckle,
  which costs the held-out SSIM and LPIPS. It also carries one region's change into its
  neighbours, which is why the shipped model does not use it (docs/relight_train.md).

  relit, conditioning [..., H, W, 3]; masks [..., H, W] coverage in [0, 1]; sigma >= 0 (0: the
  relit images unchanged). Pixels blend by their coverage: background pixels keep `relit`.
  -> [..., H, W, 3] float32.
  """
  relit = jnp.asarray(relit, jnp.float32)
  if not sigma > 0:
    return relit
  cond = jnp.asarray(conditioning, jnp.float32)
  w = jnp.clip(jnp.asarray(masks, jnp.float32), 0.0, 1.0)[..., None]
  change = relit - cond
  return cond + w * masked_blur(change, masks, sigma) + (1.0 - w) * change
