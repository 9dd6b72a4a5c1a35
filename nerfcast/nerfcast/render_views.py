"""Rendering a trained field's views chunk by chunk, and their display conversions.

Rays go to the devices `chunk` at a time (the chunk split over the 'data'
axis) and only that chunk's outputs are ever on device, so memory is bounded
by the chunk size, whatever the image size. Used by the trainer's evaluation
and by nerfcast.render_cli.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from tqdm import tqdm

from eval import imageio
from eval import sharding
from nerfcast import compile_options

# Per-ray outputs kept when rendering (anything else the model returns is dropped on device).
RENDER_KEYS = ("rgb", "acc", "depth", "normals", "normals_pred")


def make_render_chunk(graphdef, mesh, compute_dtype=jnp.float32):
  """Jitted (model_state, rays [C, ...]) -> outputs [C, ...], rays sharded over 'data'."""

  @functools.partial(jax.jit, in_shardings=(sharding.replicated(mesh), sharding.batch_sharding(mesh)),
                     out_shardings=sharding.batch_sharding(mesh),
                     compiler_options=compile_options.COMPILER_OPTIONS)
  def render_chunk(model_state, rays):
    model = nnx.merge(graphdef, model_state)
    out = model(rays, rng=jax.random.key(0), train=False, compute_dtype=compute_dtype)
    return {k: out[k].astype(jnp.float32) for k in RENDER_KEYS if k in out}

  return render_chunk


def render_rays(render_chunk, model_state, rays: dict, mesh, chunk: int = 4096,
                progress: bool = False) -> dict:
  """Renders rays [..., k] (numpy) chunk by chunk; returns numpy outputs [...]."""
  lead = rays["image_ids"].shape
  n = int(np.prod(lead))
  flat = {k: np.asarray(v).reshape((n,) + np.asarray(v).shape[len(lead):]) for k, v in rays.items()}
  ndev = mesh.devices.size
  chunk = max(ndev, (chunk // ndev) * ndev)
  outs: dict[str, list] = {}
  starts = range(0, n, chunk)
  for s in tqdm(starts, desc="render", leave=False, disable=not progress):
    piece = {k: v[s:s + chunk] for k, v in flat.items()}
    m = piece["image_ids"].shape[0]
    if m < chunk:  # pad the last chunk so every call has one shape (one compilation)
      piece = {k: np.concatenate([v, np.repeat(v[-1:], chunk - m, 0)]) for k, v in piece.items()}
    result = sharding.to_host(render_chunk(model_state, sharding.shard_full_batch(piece, mesh)))
    for k, v in result.items():
      outs.setdefault(k, []).append(np.asarray(v)[:m])
  return {k: np.concatenate(v).reshape(lead + v[0].shape[1:]) for k, v in outs.items()}


def render_images(render_chunk, model_state, rays: dict, mesh, chunk: int = 4096,
                  progress: bool = False) -> dict:
  """Rays [N, H, W, ...] -> outputs [N, H, W, ...], one image at a time."""
  per_image = [render_rays(render_chunk, model_state, {k: v[i] for k, v in rays.items()}, mesh, chunk)
               for i in tqdm(range(rays["image_ids"].shape[0]), desc="views", leave=False,
                             disable=not progress)]
  return {k: np.stack([p[k] for p in per_image]) for k in per_image[0]}


def depth_to_unit(depth: np.ndarray, near: np.ndarray, far: np.ndarray) -> np.ndarray:
  """Depth [H, W] -> [0, 1] over the frame's [min near, max far] range."""
  lo, hi = float(np.min(near)), float(np.max(far))
  return np.clip((depth - lo) / max(hi - lo, 1e-9), 0.0, 1.0)


def normals_to_unit(normals: np.ndarray) -> np.ndarray:
  """Normals [H, W, 3] (any length) -> colours (n/|n| + 1)/2; zero normals map to grey."""
  norm = np.linalg.norm(normals, axis=-1, keepdims=True)
  unit = np.where(norm > 1e-9, normals / np.maximum(norm, 1e-9), 0.0)
  return (unit + 1.0) / 2.0


def to_display(rgb: np.ndarray, color_space: str) -> np.ndarray:
  """Model colours -> sRGB in [0, 1] for PNG/video."""
  rgb = np.clip(rgb, 0.0, None)
  return np.clip(imageio.linear_to_srgb(rgb) if color_space == "linear" else rgb, 0.0, 1.0)
