"""KL autoencoder (Stable Diffusion style): 8 latent channels, downsampling 2^(levels - 1).

encode(x [B, H, W, 3] in [-1, 1]) -> (mean, logvar) [B, H/f, W/f, latent_channels], f = `downsampling`
(SD and the paper: 4 levels, f = 8, 512 -> 64x64x8; the CPU-scale model: 3 levels, f = 4,
64 -> 16x16x16); decode(z) -> [B, H, W, 3]. The diffusion model works on
`latent_scale * z`, with latent_scale = 1 / std(z) measured on data by
`measure_latent_scale` and saved with the checkpoint by the trainer.
"""
import dataclasses

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from relight import attention as attn_lib
from relight.unet import GroupNorm

LOGVAR_RANGE = (-30.0, 20.0)  # SD's clamp: keeps exp(logvar) finite


@gin.configurable
@dataclasses.dataclass(frozen=True)
class VAEConfig:
  """Widths per level; len(channels) - 1 downsamplings (4 levels -> factor 8, 3 -> 4).

  gin_configs/relight/paper.gin sets SD's autoencoder: 128/256/512/512, 2 res blocks.
  """
  channels: tuple[int, ...] = (32, 64, 64, 64)
  num_res_blocks: int = 1
  latent_channels: int = 8
  norm_groups: int = 8
  mid_attention: bool = True

  def __post_init__(self):
    if len(self.channels) < 1:
      raise ValueError(f"VAEConfig: need at least one level, got {self.channels}")
    if any(c % self.norm_groups for c in self.channels):
      raise ValueError(f"VAEConfig: widths {self.channels} not divisible by {self.norm_groups}")

  @property
  def downsampling(self):
    return 2 ** (len(self.channels) - 1)


class VAEResBlock(nnx.Module):
  def __init__(self, cin, cout, groups, *, rngs):
    self.norm1 = GroupNorm(cin, groups, rngs=rngs)
    self.conv1 = nnx.Conv(cin, cout, (3, 3), rngs=rngs)
    self.norm2 = GroupNorm(cout, groups, rngs=rngs)
    self.conv2 = nnx.Conv(cout, cout, (3, 3), rngs=rngs)
    self.skip = nnx.Conv(cin, cout, (1, 1), rngs=rngs) if cin != cout else None

  def __call__(self, x):
    h = self.conv1(nnx.silu(self.norm1(x)))
    h = self.conv2(nnx.silu(self.norm2(h)))
    return h + (x if self.skip is None else self.skip(x))


class SelfAttention2D(nnx.Module):
  """Single-head self-attention over the pixels of one image (the mid block)."""

  def __init__(self, c, groups, *, rngs):
    self.norm = GroupNorm(c, groups, rngs=rngs)
    self.qkv = nnx.Linear(c, 3 * c, rngs=rngs)
    self.out = nnx.Linear(c, c, rngs=rngs)

  def __call__(self, x):
    b, h, w, c = x.shape
    q, k, v = jnp.split(self.qkv(self.norm(x).reshape(b, h * w, 1, c)), 3, axis=-1)
    return x + self.out(attn_lib.attention(q, k, v).reshape(b, h, w, c))


class MidBlock(nnx.Module):
  def __init__(self, c, cfg, *, rngs):
    self.res1 = VAEResBlock(c, c, cfg.norm_groups, rngs=rngs)
    self.attn = SelfAttention2D(c, cfg.norm_groups, rngs=rngs) if cfg.mid_attention else None
    self.res2 = VAEResBlock(c, c, cfg.norm_groups, rngs=rngs)

  def __call__(self, x):
    x = self.res1(x)
    if self.attn is not None:
      x = self.attn(x)
    return self.res2(x)


class Encoder(nnx.Module):
  def __init__(self, cfg, *, rngs):
    self.conv_in = nnx.Conv(3, cfg.channels[0], (3, 3), rngs=rngs)
    layers, c = [], cfg.channels[0]
    for level, width in enumerate(cfg.channels):
      for _ in range(cfg.num_res_blocks):
        layers.append(VAEResBlock(c, width, cfg.norm_groups, rngs=rngs))
        c = width
      if level < len(cfg.channels) - 1:
        layers.append(nnx.Conv(c, c, (3, 3), strides=(2, 2), rngs=rngs))
    self.layers = nnx.List(layers)
    self.mid = MidBlock(c, cfg, rngs=rngs)
    self.norm_out = GroupNorm(c, cfg.norm_groups, rngs=rngs)
    self.conv_out = nnx.Conv(c, 2 * cfg.latent_channels, (3, 3), rngs=rngs)

  def __call__(self, x):
    x = self.conv_in(x)
    for layer in self.layers:
      x = layer(x)
    x = self.mid(x)
    return self.conv_out(nnx.silu(self.norm_out(x)))


class Decoder(nnx.Module):
  def __init__(self, cfg, *, rngs):
    c = cfg.channels[-1]
    self.conv_in = nnx.Conv(cfg.latent_channels, c, (3, 3), rngs=rngs)
    self.mid = MidBlock(c, cfg, rngs=rngs)
    layers = []
    for level in reversed(range(len(cfg.channels))):
      width = cfg.channels[level]
      for _ in range(cfg.num_res_blocks + 1):
        layers.append(VAEResBlock(c, width, cfg.norm_groups, rngs=rngs))
        c = width
      if level > 0:
        layers.append(nnx.Conv(c, c, (3, 3), rngs=rngs))  # after a 2x nearest upsample
    self.layers = nnx.List(layers)
    self.norm_out = GroupNorm(c, cfg.norm_groups, rngs=rngs)
    self.conv_out = nnx.Conv(c, 3, (3, 3), rngs=rngs)

  def __call__(self, z):
    x = self.mid(self.conv_in(z))
    for layer in self.layers:
      if isinstance(layer, nnx.Conv):
        b, h, w, c = x.shape
        x = jax.image.resize(x, (b, 2 * h, 2 * w, c), "nearest")
      x = layer(x)
    return self.conv_out(nnx.silu(self.norm_out(x)))


class KLAutoencoder(nnx.Module):
  def __init__(self, config: VAEConfig, *, rngs: nnx.Rngs):
    self.config = config
    self.encoder = Encoder(config, rngs=rngs)
    self.decoder = Decoder(config, rngs=rngs)

  def encode(self, x):
    """x [B, H, W, 3] in [-1, 1] -> (mean, logvar), each [B, H/f, W/f, latent]."""
    f = self.config.downsampling
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1] % f or x.shape[2] % f:
      raise ValueError(f"KLAutoencoder.encode: need [B, H, W, 3] with H, W divisible by {f}, "
                       f"got {x.shape}")
    mean, logvar = jnp.split(self.encoder(x), 2, axis=-1)
    return mean, jnp.clip(logvar, *LOGVAR_RANGE)

  def decode(self, z):
    """z [B, h, w, latent] -> x [B, f h, f w, 3] (unbounded; ~[-1, 1] once trained)."""
    return self.decoder(z)

  def __call__(self, x, rng):
    mean, logvar = self.encode(x)
    z = sample_posterior(mean, logvar, rng)
    return self.decode(z), mean, logvar


def sample_posterior(mean, logvar, rng):
  return mean + jnp.exp(0.5 * logvar) * jax.random.normal(rng, mean.shape, mean.dtype)


def kl_to_standard_normal(mean, logvar):
  """KL(N(mean, exp(logvar)) || N(0, 1)) summed over latent dims, per example [B]."""
  kl = 0.5 * (jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar)
  return kl.reshape(kl.shape[0], -1).sum(-1)


encode_jit = nnx.jit(lambda vae, x: vae.encode(x))
decode_jit = nnx.jit(lambda vae, z: vae.decode(z))


def measure_latent_scale(vae, images, rng, *, batch_size=8):
  """1 / std of posterior samples z over `images` [M, H, W, 3] in [-1, 1].

  The scaled latents latent_scale * z then have unit standard deviation,
  the variance the noise schedule assumes (SD's 0.18215 was measured so).
  """
  total, total_sq, count = 0.0, 0.0, 0
  for i in range(0, len(images), batch_size):
    rng, sub = jax.random.split(rng)
    mean, logvar = encode_jit(vae, jnp.asarray(images[i:i + batch_size]))
    z = np.asarray(sample_posterior(mean, logvar, sub), np.float64)
    total, total_sq, count = total + z.sum(), total_sq + np.square(z).sum(), count + z.size
  if count == 0:
    raise ValueError("measure_latent_scale: no images given")
  mean = total / count
  std = float(np.sqrt(max(total_sq / count - mean ** 2, 0.0)))
  if not np.isfinite(std) or std <= 0:
    raise ValueError(f"measure_latent_scale: latent std is {std}; the VAE output is degenerate")
  return 1.0 / std
