"""Multiview UNet (Stable Diffusion 1.5 class) with 3D self-attention.

Every view is processed by the same convolutions, norms and MLPs (views are
folded into the batch); only the self-attention layers see all N views at
once: their tokens are the pixels of all views of a scene. Each view's latent
tokens cross-attend to the camera-pose tokens of that view (its raymap,
pooled; see `raymap.pose_tokens`). No parameter depends on N.

Per-view input channels: noisy latent z_i (C), clean latent of the input
image I_i (C), raymap relative to the reference camera (6), reference map (1).

Classifier-free guidance ("unconditional relighting"): for a scene with
drop_reference[b] True, no query token of any view attends to the keys of the
reference view (the view whose reference map is 1). Convolutions, norms and
the pose cross-attention act per view, so the outputs of the non-reference
views are then exact functions of the non-reference inputs: masking removes
the reference's information completely (tested). The reference view's own
tokens still attend to the other views, so a scene with N = 1 sees no
attention at all (its attention output is exactly zero, the residual path
carries it) and every row stays finite. Implementation: the keys/values of
the reference view are moved to the end of each scene's key sequence and the
key length is cut by h*w, which every attention backend supports without a
dense mask (attention is invariant to the order of keys).

timesteps: the noise level as a time in [0, 1] of the *unshifted* base
schedule (`NoiseSchedule.noise_level(t, N)`; equal to the sampling time t when
there is no log-SNR shift), 0 = clean; embedded as 1000 * t sinusoidally like
SD. Not log-SNR, which is infinite at both ends of a zero-terminal-SNR
schedule; not the shifted t, whose meaning would change with N.
"""
import dataclasses
import math

import gin
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from relight import attention as attn_lib
from relight import raymap as raymap_lib


@gin.configurable
@dataclasses.dataclass(frozen=True)
class UNetConfig:
  """UNet widths and layout. Defaults: a tiny CPU model; gin_configs/relight/paper.gin sets SD1.5's.

  The paper's layout there: 320/640/1280/1280, 2 res blocks, attention on the first 3 levels,
  head dim 64 (SD2 style) instead of SD1.5's 8 heads (same parameter count, and it fits the
  flash kernels: cuDNN and splash take head dim <= 128), context width 768 as SD1.5's text tokens.
  """
  latent_channels: int = 8
  channels: tuple[int, ...] = (32, 64)
  attention_levels: tuple[bool, ...] = (True, True)
  num_res_blocks: int = 1
  head_dim: int = 16
  norm_groups: int = 8
  context_dim: int = 32           # width of the camera-pose tokens
  pose_grid: int = 4              # pose tokens per side (grid^2 tokens per view)
  time_embed_mult: int = 4
  transformer_depth: int = 1
  attention_impl: str | None = None  # None: chosen by backend
  attention_block: int = 256
  remat: bool = False             # recompute each block's activations in the backward pass
  # Every view's time embedding also gets a code of the reference view's conditioning latents
  # pooled to pose_grid x pose_grid (how the reference is lit, where): the reference then reaches
  # every convolution of every view, not only through the 3D attention. Zero where the
  # reference is dropped (guidance), so masking still removes all of the reference.
  reference_embedding: bool = False
  # Further sets of conditioning latents per view (cond_latents then has latent_channels * (1 +
  # context_sets) channels; the first set is the one residual latents are relative to): e.g. the
  # reference lookup's normal and reflected parts and the colour-transferred view
  # (relight.lookup.CONTEXT_PARTS). They enter the first convolution after the reference map, so a
  # model of 0 widened to more keeps its function with those input weights at zero (widen_conv_in).
  context_sets: int = 0

  def __post_init__(self):
    if len(self.channels) != len(self.attention_levels):
      raise ValueError("UNetConfig: channels and attention_levels differ in length")
    for c in self.channels:
      if c % self.norm_groups or c % self.head_dim:
        raise ValueError(f"UNetConfig: width {c} not divisible by norm_groups "
                         f"{self.norm_groups} and head_dim {self.head_dim}")

  @property
  def in_channels(self):
    return (2 + self.context_sets) * self.latent_channels + 6 + 1

  @property
  def downsampling(self):
    return 2 ** (len(self.channels) - 1)


def widens(theirs: UNetConfig, ours: UNetConfig) -> bool:
  """Whether `ours` is `theirs` with more context sets (and nothing else changed)."""
  return (ours.context_sets > theirs.context_sets
          and dataclasses.replace(theirs, context_sets=ours.context_sets) == ours)


def widen_conv_in(flat_params: dict, theirs: UNetConfig, ours: UNetConfig) -> dict:
  """Flat UNet parameters ({"/path": array}) of `theirs` for `ours` (widens(theirs, ours)): the
  first convolution's kernel gains zero input weights for the new context sets, which come last
  in its input (MultiviewUNet._forward), so the widened model computes what the old one did."""
  key = "/conv_in/kernel"
  kernel = np.asarray(flat_params[key])
  extra = ours.in_channels - theirs.in_channels
  if kernel.shape[2] != theirs.in_channels:
    raise ValueError(f"widen_conv_in: {key} has {kernel.shape[2]} input channels, the config {theirs.in_channels}")
  pad = np.zeros(kernel.shape[:2] + (extra,) + kernel.shape[3:], kernel.dtype)
  return dict(flat_params, **{key: np.concatenate([kernel, pad], axis=2)})


def timestep_embedding(t, dim, max_period=10000.0):
  """Sinusoidal embedding of 1000 * t. t [B] -> [B, dim] (f32)."""
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  args = 1000.0 * t.astype(jnp.float32)[:, None] * freqs[None]
  return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


class GroupNorm(nnx.Module):
  """GroupNorm that always computes statistics in float32."""

  def __init__(self, channels, groups, *, rngs):
    self.norm = nnx.GroupNorm(channels, num_groups=groups, epsilon=1e-5, rngs=rngs)

  def __call__(self, x):
    return self.norm(x.astype(jnp.float32)).astype(x.dtype)


class LayerNorm(nnx.Module):
  def __init__(self, channels, *, rngs):
    self.norm = nnx.LayerNorm(channels, epsilon=1e-5, rngs=rngs)

  def __call__(self, x):
    return self.norm(x.astype(jnp.float32)).astype(x.dtype)


class ResBlock(nnx.Module):
  def __init__(self, cin, cout, temb_dim, groups, *, rngs):
    self.norm1 = GroupNorm(cin, groups, rngs=rngs)
    self.conv1 = nnx.Conv(cin, cout, (3, 3), rngs=rngs)
    self.temb = nnx.Linear(temb_dim, cout, rngs=rngs)
    self.norm2 = GroupNorm(cout, groups, rngs=rngs)
    self.conv2 = nnx.Conv(cout, cout, (3, 3), rngs=rngs)
    self.skip = nnx.Conv(cin, cout, (1, 1), rngs=rngs) if cin != cout else None

  def __call__(self, x, temb):
    """x [V, h, w, cin], temb [V, temb_dim] -> [V, h, w, cout]."""
    h = self.conv1(nnx.silu(self.norm1(x)))
    h = h + self.temb(nnx.silu(temb))[:, None, None, :]
    h = self.conv2(nnx.silu(self.norm2(h)))
    return h + (x if self.skip is None else self.skip(x))


class Attention(nnx.Module):
  """Multi-head attention; kv from `context` (cross) or from x (self)."""

  def __init__(self, dim, context_dim, head_dim, impl, block, *, rngs):
    self.heads, self.head_dim = dim // head_dim, head_dim
    self.to_q = nnx.Linear(dim, dim, use_bias=False, rngs=rngs)
    self.to_k = nnx.Linear(context_dim, dim, use_bias=False, rngs=rngs)
    self.to_v = nnx.Linear(context_dim, dim, use_bias=False, rngs=rngs)
    self.to_out = nnx.Linear(dim, dim, rngs=rngs)
    self.impl, self.block = impl, block

  def split_heads(self, x):
    return x.reshape(*x.shape[:-1], self.heads, self.head_dim)

  def __call__(self, x, context=None, *, kv_order=None, kv_lengths=None):
    """x [S, L, dim]; context [S, Lc, context_dim] or None.

    kv_order: optional int [S, G] permuting G equal key groups (views) of
      each sequence before attending; with kv_lengths [S] this masks groups.
    """
    ctx = x if context is None else context
    q, k, v = self.split_heads(self.to_q(x)), self.split_heads(self.to_k(ctx)), self.split_heads(
        self.to_v(ctx))
    if kv_order is not None:
      s, lk = k.shape[:2]
      g = kv_order.shape[1]
      regroup = lambda a: jnp.take_along_axis(
          a.reshape(s, g, lk // g, *a.shape[2:]), kv_order[:, :, None, None, None], axis=1
      ).reshape(a.shape)
      k, v = regroup(k), regroup(v)
    out = attn_lib.attention(q, k, v, kv_lengths=kv_lengths, implementation=self.impl,
                             block_q=self.block, block_k=self.block)
    return self.to_out(out.reshape(*x.shape[:-1], -1))


class FeedForward(nnx.Module):
  """GEGLU MLP, 4x width."""

  def __init__(self, dim, *, rngs):
    self.proj = nnx.Linear(dim, 8 * dim, rngs=rngs)
    self.out = nnx.Linear(4 * dim, dim, rngs=rngs)

  def __call__(self, x):
    a, gate = jnp.split(self.proj(x), 2, axis=-1)
    return self.out(a * nnx.gelu(gate))


class TransformerBlock(nnx.Module):
  def __init__(self, dim, cfg, *, rngs):
    self.norm1 = LayerNorm(dim, rngs=rngs)
    self.self_attn = Attention(dim, dim, cfg.head_dim, cfg.attention_impl, cfg.attention_block,
                               rngs=rngs)
    self.norm2 = LayerNorm(dim, rngs=rngs)
    self.cross_attn = Attention(dim, cfg.context_dim, cfg.head_dim, cfg.attention_impl,
                                cfg.attention_block, rngs=rngs)
    self.norm3 = LayerNorm(dim, rngs=rngs)
    self.ff = FeedForward(dim, rngs=rngs)

  def __call__(self, x, context, num_views, kv_order, kv_lengths):
    """x [B*N, hw, dim] per-view tokens; context [B*N, T, context_dim]."""
    bn, hw, dim = x.shape
    scene = self.norm1(x).reshape(bn // num_views, num_views * hw, dim)  # 3D: all views
    x = x + self.self_attn(scene, kv_order=kv_order, kv_lengths=kv_lengths).reshape(bn, hw, dim)
    x = x + self.cross_attn(self.norm2(x), context)  # per view, to its own pose tokens
    return x + self.ff(self.norm3(x))


class SpatialTransformer(nnx.Module):
  def __init__(self, dim, cfg, *, rngs):
    self.norm = GroupNorm(dim, cfg.norm_groups, rngs=rngs)
    self.proj_in = nnx.Linear(dim, dim, rngs=rngs)
    self.blocks = nnx.List([TransformerBlock(dim, cfg, rngs=rngs)
                            for _ in range(cfg.transformer_depth)])
    self.proj_out = nnx.Linear(dim, dim, rngs=rngs)

  def __call__(self, x, context, num_views, kv_order, kv_lengths):
    v, h, w, c = x.shape
    t = self.proj_in(self.norm(x).reshape(v, h * w, c))
    for block in self.blocks:
      t = block(t, context, num_views, kv_order, kv_lengths)
    return x + self.proj_out(t).reshape(v, h, w, c)


class Downsample(nnx.Module):
  def __init__(self, c, *, rngs):
    self.conv = nnx.Conv(c, c, (3, 3), strides=(2, 2), rngs=rngs)

  def __call__(self, x):
    return self.conv(x)


class Upsample(nnx.Module):
  def __init__(self, c, *, rngs):
    self.conv = nnx.Conv(c, c, (3, 3), rngs=rngs)

  def __call__(self, x):
    v, h, w, c = x.shape
    return self.conv(jax.image.resize(x, (v, 2 * h, 2 * w, c), "nearest"))


class PoseEncoder(nnx.Module):
  """Raymap -> camera-pose tokens [V, grid^2, context_dim]."""

  def __init__(self, cfg, *, rngs):
    self.grid = cfg.pose_grid
    self.embed = nnx.Linear(6, cfg.context_dim, rngs=rngs)
    self.position = nnx.Param(
        0.02 * jax.random.normal(rngs.params(), (cfg.pose_grid ** 2, cfg.context_dim)))
    self.mlp = nnx.Linear(cfg.context_dim, cfg.context_dim, rngs=rngs)

  def __call__(self, raymap):
    tokens = raymap_lib.pose_tokens(raymap, self.grid)
    h = self.embed(tokens) + self.position[...].astype(tokens.dtype)
    return self.mlp(nnx.silu(h))


class MultiviewUNet(nnx.Module):
  """Denoiser over [B, N, h, w, C] latents; see the module docstring."""

  def __init__(self, config: UNetConfig, *, rngs: nnx.Rngs):
    cfg = self.config = config
    temb_dim = cfg.time_embed_mult * cfg.channels[0]
    self.time_mlp1 = nnx.Linear(cfg.channels[0], temb_dim, rngs=rngs)
    self.time_mlp2 = nnx.Linear(temb_dim, temb_dim, rngs=rngs)
    self.pose_encoder = PoseEncoder(cfg, rngs=rngs)
    if cfg.reference_embedding:
      self.reference_mlp1 = nnx.Linear(cfg.pose_grid ** 2 * cfg.latent_channels, temb_dim, rngs=rngs)
      self.reference_mlp2 = nnx.Linear(temb_dim, temb_dim, rngs=rngs)
    self.conv_in = nnx.Conv(cfg.in_channels, cfg.channels[0], (3, 3), rngs=rngs)
    res = lambda a, b: ResBlock(a, b, temb_dim, cfg.norm_groups, rngs=rngs)
    xf = lambda c: SpatialTransformer(c, cfg, rngs=rngs)

    # Down path; skip widths recorded for the up path.
    down, skips, c = [], [cfg.channels[0]], cfg.channels[0]
    for level, (width, has_attn) in enumerate(zip(cfg.channels, cfg.attention_levels)):
      for _ in range(cfg.num_res_blocks):
        down.append((res(c, width), xf(width) if has_attn else None))
        c = width
        skips.append(c)
      if level < len(cfg.channels) - 1:
        down.append((Downsample(c, rngs=rngs), None))
        skips.append(c)
    self.down = nnx.List([nnx.List(list(p)) for p in down])
    self.mid = nnx.List([res(c, c), xf(c), res(c, c)])

    up = []
    for level in reversed(range(len(cfg.channels))):
      width, has_attn = cfg.channels[level], cfg.attention_levels[level]
      for _ in range(cfg.num_res_blocks + 1):
        up.append((res(c + skips.pop(), width), xf(width) if has_attn else None))
        c = width
      if level > 0:
        up.append((Upsample(c, rngs=rngs), None))
    self.up = nnx.List([nnx.List(list(p)) for p in up])
    self.norm_out = GroupNorm(c, cfg.norm_groups, rngs=rngs)
    self.conv_out = nnx.Conv(c, cfg.latent_channels, (3, 3), rngs=rngs)

  def __call__(self, noisy_latents, cond_latents, raymaps, reference_map, timesteps, *,
               drop_reference=None, compute_dtype=jnp.float32) -> jax.Array:
    """Predicts the schedule's target (epsilon or v) for every view.

    Args:
      noisy_latents: [B, N, h, w, C]; cond_latents: [B, N, h, w, C * (1 + context_sets)].
      raymaps: [B, N, h, w, 6] (origin, direction) relative to the reference camera.
      reference_map: [B, N, h, w, 1], ones on the (single) reference view.
      timesteps: [B] noise level in [0, 1] (`NoiseSchedule.noise_level`).
      drop_reference: optional bool [B]; True masks the reference view's keys.
      compute_dtype: dtype of matmuls/convs (params stay float32; norms and
        softmax statistics are float32).
    Returns:
      [B, N, h, w, C] float32.
    """
    cfg = self.config
    h, w = noisy_latents.shape[2:4]
    if h % cfg.downsampling or w % cfg.downsampling:
      raise ValueError(f"MultiviewUNet: latent size {h}x{w} not divisible by {cfg.downsampling}")
    model = self
    if jnp.dtype(compute_dtype) != jnp.float32:
      graphdef, state = nnx.split(self)
      model = nnx.merge(graphdef, jax.tree.map(lambda p: p.astype(compute_dtype), state))
    return model._forward(noisy_latents, cond_latents, raymaps, reference_map, timesteps,
                          drop_reference, compute_dtype)

  def _forward(self, noisy, cond, raymaps, ref_map, t, drop_reference, dtype):
    cfg = self.config
    b, n, h, w, _ = noisy.shape
    fold = lambda a: a.reshape(b * n, *a.shape[2:])
    c = cfg.latent_channels
    x = jnp.concatenate([noisy, cond[..., :c], raymaps, ref_map, cond[..., c:]], axis=-1)
    x = fold(x).astype(dtype)

    is_ref = raymap_lib.reference_views(ref_map)  # [B, N]
    kv_order, drop = None, None
    if drop_reference is not None:
      # Reference view last in each scene's key order; cut it off where dropped.
      kv_order = jnp.argsort(is_ref.astype(jnp.int32), axis=1, stable=True)
      drop = jnp.asarray(drop_reference, bool).reshape(b) & is_ref.any(axis=1)
    temb = timestep_embedding(t, cfg.channels[0])
    temb = self.time_mlp2(nnx.silu(self.time_mlp1(temb.astype(dtype))))
    if cfg.reference_embedding:
      temb = temb + self._reference_code(cond[..., :cfg.latent_channels], is_ref, drop, dtype)
    temb = jnp.repeat(temb, n, axis=0)  # [B*N, temb]
    context = self.pose_encoder(fold(raymaps).astype(dtype))

    def lengths_at(x):
      if drop_reference is None:
        return None
      tokens = x.shape[1] * x.shape[2]
      return jnp.where(drop, (n - 1) * tokens, n * tokens).astype(jnp.int32)

    checkpoint = nnx.remat if cfg.remat else (lambda f: f)
    run_res = checkpoint(lambda blk, x, temb: blk(x, temb))
    run_xf = checkpoint(lambda blk, x, ctx, order, lengths: blk(x, ctx, n, order, lengths))

    def apply(layer, x):
      block, xf = layer
      x = run_res(block, x, temb) if isinstance(block, ResBlock) else block(x)
      if xf is not None:
        x = run_xf(xf, x, context, kv_order, lengths_at(x))
      return x

    x = self.conv_in(x)
    skips = [x]
    for layer in self.down:
      x = apply(layer, x)
      skips.append(x)
    x = run_res(self.mid[0], x, temb)
    x = run_xf(self.mid[1], x, context, kv_order, lengths_at(x))
    x = run_res(self.mid[2], x, temb)
    for layer in self.up:
      if isinstance(layer[0], ResBlock):
        x = jnp.concatenate([x, skips.pop()], axis=-1)
      x = apply(layer, x)
    x = self.conv_out(nnx.silu(self.norm_out(x)))
    return x.astype(jnp.float32).reshape(b, n, h, w, cfg.latent_channels)

  def _reference_code(self, cond, is_ref, drop, dtype):
    """[B, temb] code of each scene's reference conditioning latents (cond [B, N, h, w, C];
    is_ref [B, N] bool), zero for scenes in `drop` ([B] bool or None) and without a reference."""
    ref_latents = jnp.einsum("bn,bnhwc->bhwc", is_ref.astype(cond.dtype), cond)
    pooled = raymap_lib.pose_tokens(ref_latents, self.config.pose_grid).reshape(cond.shape[0], -1)
    code = self.reference_mlp2(nnx.silu(self.reference_mlp1(pooled.astype(dtype))))
    keep = is_ref.any(axis=1)
    if drop is not None:
      keep = keep & ~drop
    return jnp.where(keep[:, None], code, jnp.zeros_like(code))


def host_init(constructor, seed=0):
  """Builds an NNX module with parameters drawn on the host by numpy.

  Same distributions as flax's defaults (kernels LeCun-normal over fan-in,
  truncated at 2 std; biases 0; norm scales 1; other parameters N(0, 0.02)).
  Eager flax init compiles one XLA program per parameter shape (minutes on a
  loaded 2-core CPU); this costs one abstract trace and numpy draws.

  Args:
    constructor: () -> nnx.Module, e.g. lambda: MultiviewUNet(cfg, rngs=nnx.Rngs(0)).
    seed: numpy seed.
  """
  abstract = nnx.eval_shape(constructor)
  graphdef, params, rest = nnx.split(abstract, nnx.Param, ...)
  if jax.tree.leaves(rest):
    raise ValueError("host_init: module has non-parameter state; init it with flax")
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    keys = [k.key for k in path if isinstance(k, jax.tree_util.DictKey)]
    name, shape = str(keys[-1]), leaf.shape
    if name == "kernel":
      std = 1.0 / math.sqrt(max(math.prod(shape[:-1]), 1)) / 0.87962566103423978
      value = std * np.clip(rng.standard_normal(shape), -2.0, 2.0)
    elif name == "bias":
      value = np.zeros(shape)
    elif name == "scale":
      value = np.ones(shape)
    else:
      value = 0.02 * rng.standard_normal(shape)
    return jnp.asarray(value, leaf.dtype)

  return nnx.merge(graphdef, jax.tree_util.tree_map_with_path(draw, params), rest)


def count_params(config: UNetConfig):
  """Parameter count of a UNet config, abstractly (no allocation)."""
  abstract = nnx.eval_shape(lambda: MultiviewUNet(config, rngs=nnx.Rngs(0)))
  return sum(math.prod(p.shape) for p in jax.tree.leaves(nnx.state(abstract, nnx.Param)))
