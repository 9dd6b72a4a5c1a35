"""Render a trained run: test views, depth and normal maps, a turntable video.

  python -m nerfcast.render_cli --run RUN_DIR --scene SCENE_DIR [--out DIR]
      [--turntable_frames 24] [--fps 12] [--chunk 4096]

Writes into `<out>` (default `<run>/render`):
  test_preds/<frame_name>.png   predictions named after the test frames (what eval's CLI reads)
  depth/<frame_name>.png        depth, normalised to the scene's near/far range (16-bit)
  normals/<frame_name>.png      density normals (and normals_pred/ when the model has them) as (n+1)/2
  turntable.mp4                 an orbit about world up at the training cameras' mean elevation
  render_info.json              checkpoint step, image set and the metrics CLI inputs

Rendering is chunked: rays go to the devices `chunk` at a time (the chunk split
over the 'data' axis) and only that chunk's outputs are ever on device, so
memory is bounded by the chunk size, whatever the image size.
"""
from __future__ import annotations

import argparse
import functools
import json
import logging
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from tqdm import tqdm

from eval import imageio
from eval.atomic import atomic_path, atomic_write_text
from eval import sharding

log = logging.getLogger(__name__)

# Per-ray outputs kept when rendering (anything else the model returns is dropped on device).
RENDER_KEYS = ("rgb", "acc", "depth", "normals", "normals_pred")


def make_render_chunk(graphdef, mesh, compute_dtype=jnp.float32):
  """Jitted (model_state, rays [C, ...]) -> outputs [C, ...], rays sharded over 'data'."""

  @functools.partial(jax.jit, in_shardings=(sharding.replicated(mesh), sharding.batch_sharding(mesh)),
                     out_shardings=sharding.batch_sharding(mesh))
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


def write_video(path: Path, frames: np.ndarray, fps: int) -> None:
  """uint8-convertible frames [F, H, W, 3] in [0, 1] -> an H.264 mp4 (written atomically)."""
  import imageio.v2 as iio  # imageio-ffmpeg backend
  frames = (np.clip(frames, 0, 1) * 255 + 0.5).astype(np.uint8)
  pad_h, pad_w = (-frames.shape[1]) % 16, (-frames.shape[2]) % 16  # codec-friendly size
  frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
  with atomic_path(path) as tmp:
    writer = iio.get_writer(str(tmp), format="FFMPEG", fps=fps, codec="libx264", quality=8,
                            macro_block_size=16, pixelformat="yuv420p")
    for f in frames:
      writer.append_data(f)
    writer.close()


def to_display(rgb: np.ndarray, color_space: str) -> np.ndarray:
  """Model colours -> sRGB in [0, 1] for PNG/video."""
  rgb = np.clip(rgb, 0.0, None)
  return np.clip(imageio.linear_to_srgb(rgb) if color_space == "linear" else rgb, 0.0, 1.0)


def render_run(run_dir, scene_dir, out_dir=None, *, turntable_frames: int = 24, fps: int = 12,
               chunk: int = 4096, step: int | None = None, num_devices: int | None = None,
               progress: bool = True) -> Path:
  """Renders everything listed in the module docstring; returns the output folder."""
  from nerfcast import train as train_lib  # a run is restored by the trainer that wrote it
  run_dir = Path(run_dir)
  out = Path(out_dir) if out_dir is not None else run_dir / "render"
  trainer = train_lib.Trainer.from_run(run_dir, scene_dir, num_devices=num_devices, step=step)
  data, mesh = trainer.data, trainer.mesh
  if data.test is None:
    from eval.errors import InputError
    raise InputError(Path(scene_dir) / "scene.json", "scene has no test frames to render")
  render_chunk = make_render_chunk(trainer.model_graphdef, mesh, trainer.compute_dtype)
  color_space = data.config.color_space
  outputs = render_images(render_chunk, trainer.model_state, data.test.rays, mesh, chunk, progress)
  for i, name in enumerate(tqdm(data.test.names, desc="write", disable=not progress)):
    imageio.write_png(out / "test_preds" / f"{name}.png", to_display(outputs["rgb"][i], color_space))
    if "depth" in outputs:
      unit = depth_to_unit(outputs["depth"][i], data.test.rays["near"][i], data.test.rays["far"][i])
      imageio.write_png(out / "depth" / f"{name}.png", unit[..., None], bits=16)
    for key in ("normals", "normals_pred"):
      if key in outputs:
        imageio.write_png(out / key / f"{name}.png", normals_to_unit(outputs[key][i]))
  if turntable_frames > 0:
    rays = data.turntable_rays(turntable_frames)
    frames = render_images(render_chunk, trainer.model_state, rays, mesh, chunk, progress)["rgb"]
    write_video(out / "turntable.mp4", to_display(frames, color_space), fps)
  info = {"run": str(run_dir), "scene": str(scene_dir), "step": trainer.step,
          "image_set": data.config.image_set, "color_space": color_space,
          "test_frames": list(data.test.names), "turntable_frames": turntable_frames}
  atomic_write_text(out / "render_info.json", json.dumps(info, indent=1))
  log.info("rendered %d test views of step %d to %s", len(data.test.names), trainer.step, out)
  return out


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m nerfcast.render_cli", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--run", required=True, help="run folder written by nerfcast.train")
  parser.add_argument("--scene", required=True, help="scene folder (its test frames are rendered)")
  parser.add_argument("--out", default=None, help="output folder (default RUN/render)")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
  parser.add_argument("--turntable_frames", type=int, default=24, help="0 disables the video")
  parser.add_argument("--fps", type=int, default=12)
  parser.add_argument("--chunk", type=int, default=4096, help="rays per device call (bounds memory)")
  parser.add_argument("--num_devices", type=int, default=None)
  args = parser.parse_args(argv)
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  from eval.errors import InputError
  try:
    out = render_run(args.run, args.scene, args.out, turntable_frames=args.turntable_frames,
                     fps=args.fps, chunk=args.chunk, step=args.step, num_devices=args.num_devices)
  except InputError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
